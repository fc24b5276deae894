"""ResNet-18 with GroupNorm: the per-camera image encoder of SUREFlow.

torchvision is not a dependency of this package (it cannot be installed next to the pinned torch
build everywhere we run), and TorchRL's ``ConvNet`` is not a ResNet, so the network is written here
by hand. Module and parameter names follow ``torchvision.models.resnet18`` exactly (``conv1``,
``bn1``, ``layer1.0.conv1``, ..., ``layer2.0.downsample.0``, ``fc``) so that torchvision-format
checkpoints load with :meth:`ResNet18GN.load_torchvision_state_dict`. Every BatchNorm of the
original is a ``GroupNorm(C // gn_divisor, C)`` here (the ``bn*`` names are kept).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import torch
from torch import nn
from torch.nn import functional as F

logger = logging.getLogger(__name__)

__all__ = ["RandomShift", "ResNet18GN", "resnet18_gn_torchvision_keys"]

# ImageNet statistics used by torchvision's pretrained ResNets.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MIN_RESOLUTION = 32
_BN_STAT_SUFFIXES = ("running_mean", "running_var", "num_batches_tracked")


def resnet18_gn_torchvision_keys() -> list[str]:
    """The ``state_dict`` keys of ``torchvision.models.resnet18(norm_layer=GroupNorm)``, in order.

    A BatchNorm resnet18 has the same keys plus ``running_mean``/``running_var``/
    ``num_batches_tracked`` for every ``bn*``/``downsample.1`` module.

    Examples:
        >>> keys = resnet18_gn_torchvision_keys()
        >>> keys[:3], keys[-2:], len(keys)
        (['conv1.weight', 'bn1.weight', 'bn1.bias'], ['fc.weight', 'fc.bias'], 62)
    """
    keys = ["conv1.weight", "bn1.weight", "bn1.bias"]
    for layer in range(1, 5):
        for block in range(2):
            p = f"layer{layer}.{block}."
            keys += [p + "conv1.weight", p + "bn1.weight", p + "bn1.bias"]
            keys += [p + "conv2.weight", p + "bn2.weight", p + "bn2.bias"]
            if layer > 1 and block == 0:
                keys += [
                    p + "downsample.0.weight",
                    p + "downsample.1.weight",
                    p + "downsample.1.bias",
                ]
    keys += ["fc.weight", "fc.bias"]
    return keys


class RandomShift(nn.Module):
    """DrQ-style random shift augmentation (Kostrikov et al., 2020; Yarats et al., 2021).

    Replicate-pads the image by ``pad`` pixels on every side and crops a random ``H x W`` window
    per sample, i.e. an integer translation of up to ``pad`` pixels. Acts only in training mode;
    in ``eval()`` it is the identity. Written by hand because TorchRL has no per-sample shift
    transform and DrQ's reference code needs kornia / square images; integer gathers are exact
    (no bilinear resampling) and work for any ``H, W``.

    Args:
        pad (int): maximum shift in pixels (DrQ uses 4 for 84x84 images).

    Examples:
        >>> aug = RandomShift(pad=4).train()
        >>> aug(torch.rand(2, 3, 84, 84)).shape
        torch.Size([2, 3, 84, 84])
    """

    def __init__(self, pad: int = 4) -> None:
        super().__init__()
        if int(pad) != pad or pad < 0:
            raise ValueError(f"RandomShift: pad must be a non-negative int, got {pad!r}")
        self.pad = int(pad)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: [N, C, H, W] floating point
        if not self.training or self.pad == 0:
            return x
        n, c, h, w = x.shape
        p = self.pad
        padded = F.pad(x, (p, p, p, p), mode="replicate")  # [N, C, H + 2p, W + 2p]
        shift = torch.randint(0, 2 * p + 1, (n, 2), device=x.device)  # [N, 2] (dy, dx)
        rows = shift[:, :1] + torch.arange(h, device=x.device)  # [N, H]
        cols = shift[:, 1:] + torch.arange(w, device=x.device)  # [N, W]
        # gather rows then columns: [N, C, H, W + 2p] -> [N, C, H, W]
        out = padded.gather(2, rows[:, None, :, None].expand(n, c, h, w + 2 * p))
        return out.gather(3, cols[:, None, None, :].expand(n, c, h, w))

    def extra_repr(self) -> str:
        return f"pad={self.pad}"


def _group_norm(channels: int, gn_divisor: int) -> nn.GroupNorm:
    if channels % gn_divisor != 0:
        raise ValueError(
            f"GroupNorm(C // gn_divisor, C) needs C divisible by gn_divisor: C={channels}, "
            f"gn_divisor={gn_divisor}"
        )
    return nn.GroupNorm(channels // gn_divisor, channels)


class BasicBlock(nn.Module):
    """torchvision's ResNet ``BasicBlock`` with GroupNorm (same attribute names)."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int, gn_divisor: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = _group_norm(planes, gn_divisor)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=1, padding=1, bias=False)
        self.bn2 = _group_norm(planes, gn_divisor)
        self.downsample: nn.Module | None = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes, 1, stride=stride, bias=False),
                _group_norm(planes, gn_divisor),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18GN(nn.Module):
    """ResNet-18 with GroupNorm, one per camera (SUREFlow image encoder).

    BasicBlock x [2, 2, 2, 2], 7x7 stride-2 ``conv1``, 3x3 stride-2 max-pool, adaptive average
    pool and ``fc = Linear(8 * base_width, out_dim)``. Every BatchNorm of torchvision's
    resnet18 is ``GroupNorm(C // gn_divisor, C)`` (16 channels per group by default).

    Input: ``[..., 3, H, W]`` with ``H, W >= 32``, either ``uint8`` in 0..255 or floating point in
    [0, 1]; the output is ``[..., out_dim]`` (any number of leading batch dims, including none).
    ImageNet mean/std normalization happens inside (non-persistent buffers, so the ``state_dict``
    keys are exactly torchvision's).

    Args:
        out_dim (int): output feature size (the token width). Default 256.
        base_width (int): channels of ``conv1``/``layer1``; layers 2-4 have 2x, 4x, 8x. Default 64.
        gn_divisor (int): channels per GroupNorm group. Default 16.
        imagenet_normalize (bool): subtract ImageNet mean / divide by std. Default True.
        name (str): the TensorDict key this encoder reads, used in error messages,
            e.g. ``"('observation', 'image')"``.
        random_shift_pad (int): if > 0, apply :class:`RandomShift` with this pad in training mode.
            Default 0 (off).
        check_finite (bool): raise on NaN/inf in floating inputs (one host sync per call).
            Default True.

    Examples:
        >>> enc = ResNet18GN(out_dim=256, name="('observation', 'image')").eval()
        >>> img = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
        >>> enc(img).shape
        torch.Size([2, 256])
        >>> enc(torch.rand(4, 2, 3, 32, 32)).shape  # extra leading batch dims
        torch.Size([4, 2, 256])
    """

    def __init__(
        self,
        out_dim: int = 256,
        base_width: int = 64,
        gn_divisor: int = 16,
        imagenet_normalize: bool = True,
        name: str = "image",
        random_shift_pad: int = 0,
        check_finite: bool = True,
    ) -> None:
        super().__init__()
        self.name = str(name)
        self.out_dim = int(out_dim)
        self.base_width = int(base_width)
        self.gn_divisor = int(gn_divisor)
        self.imagenet_normalize = bool(imagenet_normalize)
        self.check_finite = bool(check_finite)
        w = self.base_width

        self.conv1 = nn.Conv2d(3, w, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = _group_norm(w, self.gn_divisor)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(w, w, stride=1)
        self.layer2 = self._make_layer(w, 2 * w, stride=2)
        self.layer3 = self._make_layer(2 * w, 4 * w, stride=2)
        self.layer4 = self._make_layer(4 * w, 8 * w, stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(8 * w, self.out_dim)
        self.random_shift = RandomShift(random_shift_pad) if random_shift_pad > 0 else None

        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.reset_parameters()

    def _make_layer(self, inplanes: int, planes: int, stride: int) -> nn.Sequential:
        return nn.Sequential(
            BasicBlock(inplanes, planes, stride, self.gn_divisor),
            BasicBlock(planes, planes, 1, self.gn_divisor),
        )

    def reset_parameters(self) -> None:
        """torchvision's ResNet init: kaiming-normal (fan_out) convs, norm weight 1 / bias 0."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.GroupNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        self.fc.reset_parameters()

    # ------------------------------------------------------------------ input checks
    def _check_input(self, x: torch.Tensor) -> None:
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{self.name}: expected a torch.Tensor image, got {type(x).__name__}")
        shape = tuple(x.shape)
        if x.ndim < 3:
            raise ValueError(
                f"{self.name}: expected an image of shape [..., 3, H, W], got shape {shape} "
                f"(ndim={x.ndim})"
            )
        if x.shape[-3] != 3:
            hint = " (looks channels-last: permute to [..., 3, H, W])" if x.shape[-1] == 3 else ""
            raise ValueError(
                f"{self.name}: expected 3 channels at dim -3 of [..., 3, H, W], got shape "
                f"{shape}{hint}"
            )
        h, w = x.shape[-2:]
        if h < MIN_RESOLUTION or w < MIN_RESOLUTION:
            raise ValueError(f"{self.name}: H and W must be >= {MIN_RESOLUTION}, got shape {shape}")
        if x.is_complex():
            raise ValueError(
                f"{self.name}: complex dtype {x.dtype} is not an image dtype (shape {shape})"
            )
        if not x.is_floating_point() and x.dtype != torch.uint8:
            raise ValueError(
                f"{self.name}: integer images must be uint8 in 0..255 (floats in [0, 1]); "
                f"got dtype {x.dtype} with shape {shape}"
            )
        finite_check = self.check_finite and x.is_floating_point() and x.numel() > 0
        if finite_check and not bool(torch.isfinite(x).all()):
            raise ValueError(
                f"{self.name}: image contains NaN or inf (dtype {x.dtype}, shape {shape})"
            )

    # ------------------------------------------------------------------ forward
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Encode ``[..., 3, H, W]`` images into ``[..., out_dim]`` features."""
        self._check_input(x)
        batch_shape = x.shape[:-3]
        h, w = x.shape[-2:]
        if x.numel() == 0:
            return x.new_zeros((*batch_shape, self.out_dim), dtype=self.fc.weight.dtype)
        # [*B, 3, H, W] -> [N, 3, H, W] with N = prod(B) (1 for an unbatched image)
        x = x.reshape(-1, 3, h, w)
        dtype = self.fc.weight.dtype
        if x.dtype == torch.uint8:
            x = x.to(dtype) / 255.0
        else:
            x = x.to(dtype)
        if self.random_shift is not None:
            x = self.random_shift(x)  # identity in eval mode
        if self.imagenet_normalize:
            x = (x - self.mean.to(dtype)) / self.std.to(dtype)

        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))  # [N, w, H/4, W/4]
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))  # [N, 8w, H/32, W/32]
        x = torch.flatten(self.avgpool(x), 1)  # [N, 8w]
        x = self.fc(x)  # [N, out_dim]
        return x.reshape(*batch_shape, self.out_dim)  # [*B, out_dim]

    # ------------------------------------------------------------------ weights
    def load_torchvision_state_dict(
        self, state_dict: Mapping[str, torch.Tensor], strict_fc: bool = False
    ) -> list[str]:
        """Load a torchvision-format resnet18 ``state_dict``.

        BatchNorm ``running_mean``/``running_var``/``num_batches_tracked`` entries are dropped
        (GroupNorm has no running statistics) with a logged warning; an ``fc`` whose shape differs
        from ours (e.g. the 1000-class ImageNet head) is dropped with a warning and ours is kept,
        unless ``strict_fc=True``. Any other missing, unexpected or mis-shaped key raises.

        Args:
            state_dict: mapping of torchvision parameter names to tensors.
            strict_fc: raise instead of dropping a mismatched ``fc``.

        Returns:
            the list of keys that were dropped.

        Examples:
            >>> src = ResNet18GN(out_dim=1000)
            >>> dst = ResNet18GN(out_dim=256)
            >>> dst.load_torchvision_state_dict(src.state_dict())
            ['fc.weight', 'fc.bias']
        """
        if not isinstance(state_dict, Mapping):
            raise TypeError(
                f"{self.name}: expected a state_dict mapping, got {type(state_dict).__name__}"
            )
        own = self.state_dict()
        dropped_stats = [k for k in state_dict if k.endswith(_BN_STAT_SUFFIXES)]
        if dropped_stats:
            logger.warning(
                "%s: dropping %d BatchNorm running-statistics entries (GroupNorm has none); "
                "note that affine weights trained with BatchNorm are not calibrated for GroupNorm",
                self.name,
                len(dropped_stats),
            )
        sd = {k: v for k, v in state_dict.items() if k not in set(dropped_stats)}

        dropped_fc: list[str] = []
        fc_keys = ("fc.weight", "fc.bias")
        fc_mismatch = [k for k in fc_keys if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)]
        if fc_mismatch:
            msg = (
                f"{self.name}: checkpoint fc has shape "
                f"{tuple(sd['fc.weight'].shape) if 'fc.weight' in sd else None}, this encoder's fc "
                f"is {tuple(own['fc.weight'].shape)}"
            )
            if strict_fc:
                raise ValueError(msg + " (strict_fc=True)")
            logger.warning("%s; keeping the freshly initialized fc", msg)
            dropped_fc = [k for k in fc_keys if k in sd]
            for k in dropped_fc:
                del sd[k]

        missing = [k for k in own if k not in sd and k not in dropped_fc]
        unexpected = [k for k in sd if k not in own]
        mis_shaped = [
            f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}"
            for k in sd
            if k in own and tuple(sd[k].shape) != tuple(own[k].shape)
        ]
        if missing or unexpected or mis_shaped:
            raise ValueError(
                f"{self.name}: state_dict does not match torchvision resnet18 (GroupNorm) layout; "
                f"missing={missing[:8]}{'...' if len(missing) > 8 else ''}, "
                f"unexpected={unexpected[:8]}{'...' if len(unexpected) > 8 else ''}, "
                f"shape mismatches={mis_shaped[:8]}"
            )
        self.load_state_dict(sd, strict=not dropped_fc)
        return dropped_stats + dropped_fc

    def extra_repr(self) -> str:
        return (
            f"name={self.name!r}, out_dim={self.out_dim}, base_width={self.base_width}, "
            f"gn_divisor={self.gn_divisor}, imagenet_normalize={self.imagenet_normalize}"
        )
