from __future__ import annotations

import logging

import pytest
import torch
from torch import nn

from sureflow_rl.modules.encoders import StateEncoder
from sureflow_rl.modules.resnet_gn import RandomShift, ResNet18GN, resnet18_gn_torchvision_keys

IMAGE_KEY = "('observation', 'image')"

# torchvision.models.resnet18() state_dict keys without BatchNorm running statistics, i.e. the
# keys of resnet18(norm_layer=GroupNorm). Hard-coded on purpose (independent of the library).
TORCHVISION_RESNET18_GN_KEYS = [
    "conv1.weight", "bn1.weight", "bn1.bias",
    "layer1.0.conv1.weight", "layer1.0.bn1.weight", "layer1.0.bn1.bias",
    "layer1.0.conv2.weight", "layer1.0.bn2.weight", "layer1.0.bn2.bias",
    "layer1.1.conv1.weight", "layer1.1.bn1.weight", "layer1.1.bn1.bias",
    "layer1.1.conv2.weight", "layer1.1.bn2.weight", "layer1.1.bn2.bias",
    "layer2.0.conv1.weight", "layer2.0.bn1.weight", "layer2.0.bn1.bias",
    "layer2.0.conv2.weight", "layer2.0.bn2.weight", "layer2.0.bn2.bias",
    "layer2.0.downsample.0.weight", "layer2.0.downsample.1.weight", "layer2.0.downsample.1.bias",
    "layer2.1.conv1.weight", "layer2.1.bn1.weight", "layer2.1.bn1.bias",
    "layer2.1.conv2.weight", "layer2.1.bn2.weight", "layer2.1.bn2.bias",
    "layer3.0.conv1.weight", "layer3.0.bn1.weight", "layer3.0.bn1.bias",
    "layer3.0.conv2.weight", "layer3.0.bn2.weight", "layer3.0.bn2.bias",
    "layer3.0.downsample.0.weight", "layer3.0.downsample.1.weight", "layer3.0.downsample.1.bias",
    "layer3.1.conv1.weight", "layer3.1.bn1.weight", "layer3.1.bn1.bias",
    "layer3.1.conv2.weight", "layer3.1.bn2.weight", "layer3.1.bn2.bias",
    "layer4.0.conv1.weight", "layer4.0.bn1.weight", "layer4.0.bn1.bias",
    "layer4.0.conv2.weight", "layer4.0.bn2.weight", "layer4.0.bn2.bias",
    "layer4.0.downsample.0.weight", "layer4.0.downsample.1.weight", "layer4.0.downsample.1.bias",
    "layer4.1.conv1.weight", "layer4.1.bn1.weight", "layer4.1.bn1.bias",
    "layer4.1.conv2.weight", "layer4.1.bn2.weight", "layer4.1.bn2.bias",
    "fc.weight", "fc.bias",
]  # fmt: skip
# torchvision resnet18 (BatchNorm, 1000 classes): 11,689,512 parameters. BN and GN have the same
# affine parameters, so GN with a 1000-class fc has the same count; fc 512->256 instead of
# 512->1000 removes 512 * 744 + 744 = 381,672 parameters.
RESNET18_1000_PARAMS = 11_689_512
RESNET18_GN_256_PARAMS = 11_307_840


def _tiny(**kwargs) -> ResNet18GN:
    """Same architecture, 4x narrower: keeps the behaviour tests fast on CPU."""
    return ResNet18GN(base_width=16, gn_divisor=8, **kwargs)


def _n_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def _bn_style_state_dict(model: ResNet18GN, fc_out: int = 1000) -> dict[str, torch.Tensor]:
    """A torchvision-BatchNorm-format state dict (running stats, 1000-class fc) from ``model``."""
    sd = {}
    for k, v in model.state_dict().items():
        sd[k] = v.clone() + 0.5
        if k.endswith(".weight") and (k.startswith("bn") or ".bn" in k or "downsample.1" in k):
            prefix = k[: -len("weight")]
            sd[prefix + "running_mean"] = torch.zeros_like(v)
            sd[prefix + "running_var"] = torch.ones_like(v)
            sd[prefix + "num_batches_tracked"] = torch.tensor(7)
    sd["fc.weight"] = torch.randn(fc_out, 512)
    sd["fc.bias"] = torch.randn(fc_out)
    return sd


@pytest.fixture(scope="module")
def resnet() -> ResNet18GN:
    torch.manual_seed(0)
    return ResNet18GN(out_dim=256, name=IMAGE_KEY).eval()


class TestResNet18GN:
    @pytest.mark.parametrize("res", [32, 64, 84, 128])
    def test_shapes_uint8_and_float(self, resnet, res):
        u8 = torch.randint(0, 256, (2, 3, res, res), dtype=torch.uint8)
        out_u8 = resnet(u8)
        out_f = resnet(u8.float() / 255.0)
        assert out_u8.shape == (2, 256) and out_u8.dtype == torch.float32
        assert torch.isfinite(out_u8).all()
        # uint8 0..255 and float [0, 1] are the same image
        torch.testing.assert_close(out_u8, out_f, rtol=1e-5, atol=1e-5)

    def test_non_square_and_leading_dims(self, resnet):
        x = torch.randint(0, 256, (4, 2, 3, 48, 96), dtype=torch.uint8)  # [T, B, 3, H, W]
        out = resnet(x)
        assert out.shape == (4, 2, 256)
        torch.testing.assert_close(out[1, 0], resnet(x[1, 0:1])[0], rtol=1e-5, atol=1e-5)
        assert resnet(x[0, 0]).shape == (256,)  # unbatched [3, H, W]
        assert resnet(torch.zeros(0, 3, 32, 32)).shape == (0, 256)

    def test_imagenet_normalization_is_non_persistent(self, resnet):
        buffers = dict(resnet.named_buffers())
        assert set(buffers) == {"mean", "std"}
        assert not set(buffers) & set(resnet.state_dict())
        model = _tiny().eval()
        no_norm = _tiny(imagenet_normalize=False).eval()
        no_norm.load_state_dict(model.state_dict())
        x = torch.rand(1, 3, 32, 32)
        assert not torch.allclose(no_norm(x), model(x))

    @pytest.mark.parametrize(
        "x, match",
        [
            (torch.zeros(32, 32, dtype=torch.uint8), r"ndim=2"),
            (torch.zeros(2, 4, 32, 32, dtype=torch.uint8), r"3 channels.*\(2, 4, 32, 32\)"),
            (torch.zeros(2, 32, 32, 3, dtype=torch.uint8), r"channels-last"),
            (torch.zeros(2, 3, 31, 64), r">= 32.*\(2, 3, 31, 64\)"),
            (torch.zeros(2, 3, 64, 16), r">= 32.*\(2, 3, 64, 16\)"),
            (torch.zeros(2, 3, 32, 32, dtype=torch.int32), r"uint8.*torch.int32"),
            (torch.zeros(2, 3, 32, 32, dtype=torch.int64), r"uint8.*torch.int64"),
            (torch.zeros(2, 3, 32, 32, dtype=torch.complex64), r"complex"),
        ],
    )
    def test_bad_input_raises_naming_key(self, resnet, x, match):
        with pytest.raises(ValueError, match=match) as err:
            resnet(x)
        assert IMAGE_KEY in str(err.value)

    @pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
    def test_non_finite_raises_naming_key(self, resnet, bad):
        x = torch.rand(2, 3, 32, 32)
        x[1, 2, 3, 4] = bad
        with pytest.raises(ValueError, match="NaN or inf") as err:
            resnet(x)
        assert IMAGE_KEY in str(err.value) and "(2, 3, 32, 32)" in str(err.value)

    def test_gradient_reaches_every_parameter(self):
        torch.manual_seed(1)
        model = _tiny(out_dim=16, random_shift_pad=4).train()
        x = torch.rand(2, 3, 64, 64)
        model(x).pow(2).sum().backward()
        for name, p in model.named_parameters():
            assert p.grad is not None, name
            assert p.grad.abs().sum() > 0, name

    def test_eval_deterministic_and_shift_only_in_training(self):
        torch.manual_seed(2)
        model = _tiny(out_dim=32, random_shift_pad=4)
        x = torch.randint(0, 256, (8, 3, 64, 64), dtype=torch.uint8)
        model.eval()
        a, b = model(x), model(x)
        assert torch.equal(a, b)
        # without the shift module the same weights give the same eval output
        plain = _tiny(out_dim=32).eval()
        plain.load_state_dict(model.state_dict())
        torch.testing.assert_close(plain(x), a)
        model.train()
        c, d = model(x), model(x)
        assert not torch.allclose(c, a) and not torch.allclose(c, d)
        plain.train()  # GroupNorm has no batch statistics: train == eval without augmentation
        torch.testing.assert_close(plain(x), a)

    def test_random_shift_is_an_integer_crop_of_the_padded_image(self):
        torch.manual_seed(3)
        pad = 4
        aug = RandomShift(pad)
        x = torch.rand(6, 3, 40, 36)
        assert torch.equal(aug.eval()(x), x)
        aug.train()
        y = aug(x)
        assert y.shape == x.shape
        padded = nn.functional.pad(x, (pad,) * 4, mode="replicate")
        n_shifted = 0
        for i in range(x.shape[0]):
            matches = [
                (dy, dx)
                for dy in range(2 * pad + 1)
                for dx in range(2 * pad + 1)
                if torch.equal(y[i], padded[i, :, dy : dy + 40, dx : dx + 36])
            ]
            assert matches, f"sample {i} is not a crop of the padded image"
            n_shifted += (pad, pad) not in matches
        assert n_shifted > 0
        with pytest.raises(ValueError):
            RandomShift(-1)

    def test_param_count_and_torchvision_keys(self):
        assert len(TORCHVISION_RESNET18_GN_KEYS) == 62
        model = ResNet18GN(out_dim=256)
        assert list(model.state_dict()) == TORCHVISION_RESNET18_GN_KEYS
        assert resnet18_gn_torchvision_keys() == TORCHVISION_RESNET18_GN_KEYS
        assert _n_params(model) == RESNET18_GN_256_PARAMS
        assert _n_params(ResNet18GN(out_dim=1000)) == RESNET18_1000_PARAMS
        groups = {
            m.num_groups * 16 == m.num_channels
            for m in model.modules()
            if isinstance(m, nn.GroupNorm)
        }
        assert groups == {True}
        assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in model.modules())

    def test_torchvision_key_sets_match(self):
        models = pytest.importorskip("torchvision.models")
        tv_gn = models.resnet18(num_classes=256, norm_layer=lambda c: nn.GroupNorm(c // 16, c))
        ours = ResNet18GN(out_dim=256)
        assert list(tv_gn.state_dict()) == list(ours.state_dict())
        assert {k: v.shape for k, v in tv_gn.state_dict().items()} == {
            k: v.shape for k, v in ours.state_dict().items()
        }
        tv_bn = models.resnet18()
        assert _n_params(tv_bn) == RESNET18_1000_PARAMS
        dropped = ours.load_torchvision_state_dict(tv_bn.state_dict())
        assert "fc.weight" in dropped
        ours.load_torchvision_state_dict(tv_gn.state_dict(), strict_fc=True)
        x = torch.rand(2, 3, 64, 64)
        tv_gn.eval(), ours.eval()
        mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
        std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        torch.testing.assert_close(ours(x), tv_gn((x - mean) / std), rtol=1e-4, atol=1e-4)

    def test_init_like_torchvision(self):
        torch.manual_seed(4)
        model = ResNet18GN()
        for m in model.modules():
            if isinstance(m, nn.GroupNorm):
                assert torch.all(m.weight == 1) and torch.all(m.bias == 0)
        w = model.layer3[0].conv1.weight
        fan_out = w.shape[0] * w.shape[2] * w.shape[3]
        assert abs(w.std().item() - (2.0 / fan_out) ** 0.5) < 0.1 * (2.0 / fan_out) ** 0.5

    def test_load_torchvision_state_dict(self, caplog):
        src = ResNet18GN(out_dim=256)
        dst = ResNet18GN(out_dim=256)
        fc_before = dst.fc.weight.detach().clone()
        sd = _bn_style_state_dict(src)
        with caplog.at_level(logging.WARNING, logger="sureflow_rl.modules.resnet_gn"):
            dropped = dst.load_torchvision_state_dict(sd)
        assert "running_mean" in "".join(dropped) and "fc.weight" in dropped
        assert "BatchNorm" in caplog.text and "fc" in caplog.text
        torch.testing.assert_close(
            dst.layer2[0].downsample[1].weight, sd["layer2.0.downsample.1.weight"]
        )
        torch.testing.assert_close(dst.conv1.weight, sd["conv1.weight"])
        assert torch.equal(dst.fc.weight, fc_before)

        with pytest.raises(ValueError, match="strict_fc"):
            dst.load_torchvision_state_dict(sd, strict_fc=True)
        extra = dict(sd, **{"layer5.0.conv1.weight": torch.zeros(1)})
        with pytest.raises(ValueError, match="unexpected=.*layer5"):
            dst.load_torchvision_state_dict(extra)
        missing = {k: v for k, v in sd.items() if k != "layer1.0.conv1.weight"}
        with pytest.raises(ValueError, match="missing=.*layer1.0.conv1.weight"):
            dst.load_torchvision_state_dict(missing)
        bad_shape = dict(sd, **{"conv1.weight": torch.zeros(64, 3, 3, 3)})
        with pytest.raises(ValueError, match="conv1.weight"):
            dst.load_torchvision_state_dict(bad_shape)
        # matching fc loads with strict_fc=True
        same_fc = _bn_style_state_dict(src, fc_out=256)
        dst.load_torchvision_state_dict(same_fc, strict_fc=True)
        torch.testing.assert_close(dst.fc.weight, same_fc["fc.weight"])

    def test_gn_divisor_must_divide_width(self):
        with pytest.raises(ValueError, match="gn_divisor"):
            ResNet18GN(base_width=24, gn_divisor=16)
        small = ResNet18GN(out_dim=8, base_width=16, gn_divisor=8).eval()
        assert small(torch.rand(1, 3, 32, 32)).shape == (1, 8)


class TestStateEncoder:
    def test_shape_and_affine(self):
        enc = StateEncoder(9, 32, name="('observation', 'state')")
        x = torch.randn(4, 3, 9)
        out = enc(x)
        assert out.shape == (4, 3, 32)
        # affine: f(a + b) - f(b) = f(a) - f(0)
        a, b = torch.randn(9), torch.randn(9)
        zero = enc(torch.zeros(9))
        torch.testing.assert_close(enc(a + b) - enc(b), enc(a) - zero, rtol=1e-5, atol=1e-5)

    @pytest.mark.parametrize(
        "x, match",
        [
            (torch.zeros(4, 8), r"\[\.\.\., 9\].*\(4, 8\)"),
            (torch.tensor(1.0), r"\[\.\.\., 9\]"),
            (torch.zeros(4, 9, dtype=torch.int64), r"floating-point.*int64"),
            (torch.full((2, 9), float("nan")), "NaN or inf"),
            (torch.full((2, 9), float("inf")), "NaN or inf"),
        ],
    )
    def test_bad_input_raises_naming_key(self, x, match):
        enc = StateEncoder(9, 32, name="('observation', 'state')")
        with pytest.raises(ValueError, match=match) as err:
            enc(x)
        assert "('observation', 'state')" in str(err.value)
