"""The SUREFlow network: tokens [phi(t), e, z1, z2, zs, x_t] -> (v_hat, s_hat) (paper Fig. 2)."""
from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from .config import SUREFlowConfig
from .encoders import StateEncoder
from .fcm import FCM
from .heads import URFlowHeads
from .mamba import MambaBackbone
from .mgad import MGAD
from .resnet_gn import ResNet18GN
from .time_embedding import TimeEmbedding

__all__ = ["SUREFlowNetwork", "ContextStack", "FlowTokenizer", "ActionDecoder"]


class ContextStack(nn.Module):
    """Stacks the observation tokens ``[e, z1, z2, zs]`` into ``[B, C, d]`` (paper Eq. 3).

    Args:
        names: token names in sequence order (for error messages).

    Examples:
        >>> ContextStack(["task", "state"])(torch.zeros(2, 8), torch.ones(2, 8)).shape
        torch.Size([2, 2, 8])
    """

    def __init__(self, names: list[str]) -> None:
        super().__init__()
        self.names = list(names)

    def forward(self, *tokens: torch.Tensor) -> torch.Tensor:
        if len(tokens) != len(self.names):
            raise ValueError(
                f"ContextStack expects tokens {self.names}, got {len(tokens)} tensors."
            )
        shapes = {name: tuple(tok.shape) for name, tok in zip(self.names, tokens)}
        if any(tok.ndim != 2 for tok in tokens):
            raise ValueError(f"Observation tokens must all be [B, d]; got {shapes}.")
        batch = max(tok.shape[0] for tok in tokens)
        # A token of batch 1 (e.g. one instruction shared by the whole batch, which
        # TensorDict hands over as a single string) is broadcast to the batch.
        tokens = tuple(tok.expand(batch, -1) if tok.shape[0] == 1 else tok for tok in tokens)
        if len({tok.shape for tok in tokens}) != 1:
            raise ValueError(f"Observation tokens must all be [B, d]; got {shapes}.")
        return torch.stack(tokens, dim=1)


class FlowTokenizer(nn.Module):
    """Builds the backbone input for one flow step.

    ``phi(t)`` from the time embedding; the action chunk ``x_t`` embedded by a linear layer;
    FCM applied (when enabled) to the task token, the state/image tokens and the action
    tokens, as in the authors' code; a learned, zero-initialized position embedding.

    Args:
        config: the network configuration.

    Returns (forward):
        ``(tokens [B, 1 + C + H, d], phi [B, d])``.
    """

    def __init__(self, config: SUREFlowConfig) -> None:
        super().__init__()
        d = config.d_model
        self.chunk = config.chunk
        self.action_dim = config.action_dim
        self.has_task_token = config.use_language
        self.time_embedding = TimeEmbedding(d, config.time_frequencies, config.time_scale)
        self.action_embedding = nn.Linear(config.action_dim, d)
        self.use_fcm = config.use_fcm
        if config.use_fcm:
            self.fcm_task = FCM(d) if config.use_language else None
            self.fcm_observation = FCM(d)
            self.fcm_action = FCM(d)
        self.position_embedding = nn.Parameter(torch.zeros(1, config.num_tokens, d))

    def forward(
        self, x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if x_t.ndim != 3 or x_t.shape[1:] != (self.chunk, self.action_dim):
            raise ValueError(
                f"x_t must be [B, {self.chunk}, {self.action_dim}], got {tuple(x_t.shape)}."
            )
        batch = x_t.shape[0]
        if t.ndim == 0:
            t = t.expand(batch)
        phi = self.time_embedding(t)  # [B, d]
        actions = self.action_embedding(x_t)  # [B, H, d]
        if self.use_fcm:
            actions = self.fcm_action(actions, phi)
            if self.has_task_token:
                context = torch.cat(
                    [self.fcm_task(context[:, :1], phi), self.fcm_observation(context[:, 1:], phi)],
                    dim=1,
                )
            else:
                context = self.fcm_observation(context, phi)
        tokens = torch.cat([phi.unsqueeze(1), context, actions], dim=1)  # [B, 1 + C + H, d]
        if tokens.shape[1] != self.position_embedding.shape[1]:
            raise ValueError(
                f"Expected {self.position_embedding.shape[1]} tokens, got {tokens.shape[1]}: the "
                "context does not match the configured cameras/proprio/language."
            )
        return tokens + self.position_embedding, phi


class ActionDecoder(nn.Module):
    """Decodes the action features from the backbone output: MGAD (or the raw action tokens
    when MGAD is off, paper Sec. IV-B.1), then FCM on the decoded features.

    Args:
        config: the network configuration.
    """

    def __init__(self, config: SUREFlowConfig) -> None:
        super().__init__()
        self.chunk = config.chunk
        self.mgad = (
            MGAD(
                config.d_model,
                config.chunk,
                config.mgad_heads,
                config.mgad_ffn,
                config.mgad_layers,
                config.mgad_dropout,
            )
            if config.use_mgad
            else None
        )
        self.fcm = FCM(config.d_model) if config.use_fcm else None

    def forward(self, hidden: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
        h_a = hidden[:, -self.chunk :]  # [B, H, d] action positions
        if self.mgad is not None:
            decoded = self.mgad(h_a, hidden[:, : -self.chunk], phi)
        else:
            decoded = h_a
        if self.fcm is not None:
            decoded = self.fcm(decoded, phi)
        return decoded


class SUREFlowNetwork(nn.Module):
    """The SUREFlow velocity/uncertainty network ``f_theta(x_t, s, t)``.

    Observation encoding (:meth:`encode_observation`: one ResNet-18-GN per camera, the
    affine proprio encoder and a linear projection of the task embedding) is a separate
    call from the flow step (:meth:`forward`), so the sampler encodes once per chunk.

    Args:
        config: a :class:`SUREFlowConfig`.
        backbone: optional replacement for the Mamba backbone (any module mapping
            ``[B, L, d] -> [B, L, d]``, e.g. an ``nn.TransformerEncoder``).

    Examples:
        >>> cfg = SUREFlowConfig.preset("tiny")
        >>> net = SUREFlowNetwork(cfg)
        >>> images = {cam: torch.zeros(2, 3, 32, 32, dtype=torch.uint8) for cam in cfg.cameras}
        >>> ctx = net.encode_observation(images, torch.zeros(2, cfg.state_dim), torch.zeros(2, 16))
        >>> v, s = net(torch.randn(2, cfg.chunk, cfg.action_dim), torch.rand(2), ctx)
        >>> v.shape, s.shape
        (torch.Size([2, 10, 7]), torch.Size([2, 10, 7]))
    """

    def __init__(self, config: SUREFlowConfig, backbone: nn.Module | None = None) -> None:
        super().__init__()
        self.config = config
        d = config.d_model
        self.image_encoders = nn.ModuleDict(
            {
                cam: ResNet18GN(
                    out_dim=d,
                    base_width=config.encoder_base_width,
                    random_shift_pad=config.random_shift_pad,
                    name=cam,
                )
                for cam in config.cameras
            }
        )
        self.state_encoder = StateEncoder(config.state_dim, d) if config.use_proprio else None
        self.task_projection = (
            nn.Linear(config.task_embedding_dim, d) if config.use_language else None
        )
        names = (["task"] if config.use_language else []) + list(config.cameras)
        names += ["state"] if config.use_proprio else []
        self.context_stack = ContextStack(names)
        self.flow_tokenizer = FlowTokenizer(config)
        self.backbone = (
            backbone
            if backbone is not None
            else MambaBackbone(
                d,
                config.n_layers,
                d_intermediate=config.d_intermediate,
                ssm_cfg=dict(d_state=config.d_state, d_conv=config.d_conv, expand=config.expand),
            )
        )
        self.action_decoder = ActionDecoder(config)
        self.heads = URFlowHeads(
            d, config.action_dim, log_variance=config.use_urflow, logvar_head=config.logvar_head
        )

    @property
    def context_names(self) -> list[str]:
        """Names of the observation tokens, in sequence order."""
        return list(self.context_stack.names)

    def encode_observation(
        self,
        images: Mapping[str, torch.Tensor] | None = None,
        state: torch.Tensor | None = None,
        task_embedding: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Encodes one observation into the context tokens ``[e, z1, z2, zs]``.

        Args:
            images: camera name -> ``[B, 3, H, W]`` uint8 or float image, for every configured
                camera.
            state: ``[B, state_dim]`` normalized proprio (if ``use_proprio``).
            task_embedding: ``[B, task_embedding_dim]`` (if ``use_language``).

        Returns:
            ``[B, C, d]`` context tokens.
        """
        tokens = []
        if self.task_projection is not None:
            if task_embedding is None:
                raise ValueError("The network uses language: task_embedding is required.")
            tokens.append(self.task_projection(task_embedding))
        images = images or {}
        for cam, encoder in self.image_encoders.items():
            if cam not in images:
                raise KeyError(f"Missing image for camera {cam!r}; got {sorted(images)}.")
            tokens.append(encoder(images[cam]))
        if self.state_encoder is not None:
            if state is None:
                raise ValueError("The network uses proprio: state is required.")
            tokens.append(self.state_encoder(state))
        return self.context_stack(*tokens)

    def forward(
        self, x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One evaluation of the velocity field.

        Args:
            x_t: ``[B, H, action_dim]`` point on the probability path (normalized actions).
            t: ``[B]`` flow times (or a scalar).
            context: ``[B, C, d]`` from :meth:`encode_observation`.

        Returns:
            ``(v_hat, s_hat)``, each ``[B, H, action_dim]``; ``s_hat`` is ``None`` when
            ``use_urflow`` is off.
        """
        tokens, phi = self.flow_tokenizer(x_t, t, context)
        hidden = self.backbone(tokens)
        decoded = self.action_decoder(hidden, phi)
        return self.heads(decoded)

    def num_parameters(self, trainable_only: bool = True) -> dict[str, int]:
        """Parameter counts per component (and ``"total"``)."""
        groups = {
            "image_encoders": self.image_encoders,
            "state_encoder": self.state_encoder,
            "task_projection": self.task_projection,
            "flow_tokenizer": self.flow_tokenizer,
            "backbone": self.backbone,
            "action_decoder": self.action_decoder,
            "heads": self.heads,
        }
        out = {}
        for name, module in groups.items():
            if module is None:
                out[name] = 0
                continue
            out[name] = sum(
                p.numel() for p in module.parameters() if p.requires_grad or not trainable_only
            )
        out["total"] = sum(out.values())
        return out
