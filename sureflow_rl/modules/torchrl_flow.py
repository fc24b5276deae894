"""SUREFlow's velocity field driven by TorchRL's flow-matching policy (``FlowMatchingPolicy``).

TorchRL 0.15's :class:`torchrl.modules.FlowMatchingModel` integrates ``da/dt' = v'(o, a, t')``
with Euler steps from noise at ``t' = 0`` to the action at ``t' = 1`` on a flat observation
vector ``o`` and a flat action, then clips it to ``[low, high]``. SUREFlow integrates from noise
at ``t = 1`` to the action at ``t = 0`` (``x <- x - v / N``) on a token sequence. The two are the
same integration under the time flip ``t = 1 - t'``, ``v' = -v``:
:class:`SUREFlowVelocityNetwork` is that flip over the actor's own velocity field (the encoded
observation, flattened, is TorchRL's ``o``), and :func:`make_flow_matching_policy` wraps it in
``FlowMatchingPolicy`` with unbounded ``low`` / ``high`` (SUREFlow does not clip its normalized
chunk) between the actor's encoder and its unnormalization.

What this does not do: refinement (Alg. 1 or ``renoise``), candidates and gates live in
:meth:`SUREFlowActor.sample <sureflow_rl.modules.SUREFlowActor.sample>` only; the policy here is
the actor with refinement off. Why :class:`~sureflow_rl.modules.SUREFlowActor` keeps its own
Euler loop: it encodes the observation once per call where ``FlowMatchingModel`` concatenates
the flat observation to the action at every step, and it returns the head's log-variance and the
refinement statistics beside the chunk (``docs/design.md``, "TorchRL 0.15").
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn

__all__ = ["SUREFlowVelocityNetwork", "make_flow_matching_policy"]

CONTEXT_KEY = ("sureflow", "context_flat")
FLAT_CHUNK_KEY = ("sureflow", "chunk_flat")


class SUREFlowVelocityNetwork(nn.Module):
    """``cat(context [B, C*d], a [B, H*A], t' [B, 1]) -> -v(a, 1 - t', context) [B, H*A]``.

    The number of context tokens ``C`` follows from the input width (``d`` is the actor's
    ``d_model``).

    Args:
        actor: a :class:`~sureflow_rl.modules.SUREFlowActor`; its velocity field is evaluated
            (:meth:`~sureflow_rl.modules.SUREFlowActor.velocity`), nothing is copied.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from sureflow_rl import SUREFlowActor, SUREFlowConfig
        >>> cfg = SUREFlowConfig.preset("tiny", use_language=False)
        >>> actor = SUREFlowActor(cfg)
        >>> obs = TensorDict({("observation", cam): torch.zeros(2, 3, 32, 32, dtype=torch.uint8)
        ...                   for cam in cfg.cameras} | {("observation", "state"):
        ...                   torch.zeros(2, cfg.state_dim)}, batch_size=[2])
        >>> context = actor.encode(obs)                     # [2, C, d]
        >>> x, t = torch.randn(2, cfg.chunk * cfg.action_dim), torch.full((2, 1), 0.3)
        >>> v = SUREFlowVelocityNetwork(actor)(torch.cat([context.flatten(1), x, t], -1))
        >>> v.shape == (2, cfg.chunk * cfg.action_dim)
        True
    """

    def __init__(self, actor) -> None:
        super().__init__()
        self.actor = actor
        self.chunk_shape = (int(actor.config.chunk), int(actor.config.action_dim))
        self.d_model = int(actor.config.d_model)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        n_action = math.prod(self.chunk_shape)
        n_context = inputs.shape[-1] - n_action - 1
        if n_context <= 0 or n_context % self.d_model:
            raise ValueError(
                f"SUREFlowVelocityNetwork: inputs of width {inputs.shape[-1]}; expected C * "
                f"{self.d_model} (context tokens) + {n_action} (chunk {self.chunk_shape}) + 1 "
                "(time).")
        batch = inputs.shape[:-1]
        context, action, time = inputs.split([n_context, n_action, 1], dim=-1)
        # [*B, C*d] -> [*B, C, d]; [*B, H*A] -> [*B, H, A]; TorchRL's t' = 1 - SUREFlow's t
        v, _ = self.actor.velocity(action.reshape(*batch, *self.chunk_shape),
                                   1.0 - time.squeeze(-1),
                                   context.reshape(*batch, -1, self.d_model))
        return -v.reshape(*batch, n_action)


class _EncodeContext(TensorDictModuleBase):
    """The actor's encoded observation, flattened to ``[*B, C*d]`` (TorchRL's ``observation``)."""

    def __init__(self, actor, out_key: NestedKey) -> None:
        super().__init__()
        self.actor = actor
        self.in_keys = list(actor.in_keys)
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        context = self.actor.encode(tensordict)  # [*B, C, d]
        return tensordict.set(self.out_keys[0], context.flatten(-2))


class _UnflattenChunk(TensorDictModuleBase):
    """``[*B, H*A]`` in normalized action space -> the actor's chunk and first action keys."""

    def __init__(self, actor, in_key: NestedKey) -> None:
        super().__init__()
        self.actor = actor
        keys = actor.tensor_keys
        self.in_keys = [in_key]
        self.out_keys = [keys.action_chunk, keys.action]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        flat = tensordict.get(self.in_keys[0])
        chunk = flat.reshape(*flat.shape[:-1], self.actor.config.chunk,
                             self.actor.config.action_dim)
        chunk = self.actor.action_normalizer.unnormalize(chunk)
        tensordict.set(self.out_keys[0], chunk)
        return tensordict.set(self.out_keys[1], chunk[..., 0, :])


def make_flow_matching_policy(
    actor,
    *,
    noise_key: NestedKey = "noise",
    num_steps: int | None = None,
) -> TensorDictSequential:
    """The actor as a TorchRL ``FlowMatchingPolicy``: encode, integrate, unnormalize.

    Args:
        actor: a :class:`~sureflow_rl.modules.SUREFlowActor`.
        noise_key: the initial noise ``[*B, H*A]`` (TorchRL samples it when absent); the same
            noise, reshaped to ``[*B, H, A]``, gives the actor's chunk with refinement off.
        num_steps: Euler steps (default: the actor's ``flow_steps``).

    Returns:
        a ``TensorDictSequential`` writing the actor's chunk and action keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from sureflow_rl import SUREFlowActor, SUREFlowConfig
        >>> cfg = SUREFlowConfig.preset("tiny", use_language=False)
        >>> actor = SUREFlowActor(cfg).eval()
        >>> obs = TensorDict({("observation", cam): torch.zeros(2, 3, 32, 32, dtype=torch.uint8)
        ...                   for cam in cfg.cameras} | {("observation", "state"):
        ...                   torch.zeros(2, cfg.state_dim)}, batch_size=[2])
        >>> noise = torch.randn(2, cfg.chunk, cfg.action_dim)
        >>> with torch.no_grad():
        ...     ours = actor(obs.clone(), noise=noise, refine_steps=0)["vla_action", "chunk"]
        ...     out = make_flow_matching_policy(actor)(obs.set("noise", noise.flatten(1)))
        >>> torch.allclose(out["vla_action", "chunk"], ours, atol=1e-5)
        True
    """
    from torchrl.modules import FlowMatchingPolicy

    chunk = int(actor.config.chunk) * int(actor.config.action_dim)
    flow = FlowMatchingPolicy(
        SUREFlowVelocityNetwork(actor), chunk,
        int(actor.flow_steps if num_steps is None else num_steps),
        # SUREFlow does not clip its normalized chunk; TorchRL clips to [low, high]
        low=-math.inf, high=math.inf,
        in_keys=[CONTEXT_KEY, noise_key], out_keys=[FLAT_CHUNK_KEY],
    )
    return TensorDictSequential(_EncodeContext(actor, CONTEXT_KEY), flow,
                                _UnflattenChunk(actor, FLAT_CHUNK_KEY))
