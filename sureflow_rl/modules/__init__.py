"""SUREFlow building blocks: plain ``nn.Module``s with tensor inputs, and the TensorDict actor."""
from __future__ import annotations

from .actor import SUREFlowActor
from .config import SUREFlowConfig
from .encoders import StateEncoder
from .fcm import FCM
from .gated_execution import GatedChunkWrapper, chunk_executor
from .heads import URFlowHeads
from .language import (
    CLIPTextEncoder,
    LearnedTaskEncoder,
    MiniLMTextEncoder,
    PrecomputedTaskEncoder,
    TaskEncoder,
    make_task_encoder,
)
from .mamba import Mamba, MambaBackbone
from .mgad import MGAD
from .network import ActionDecoder, ContextStack, FlowTokenizer, SUREFlowNetwork
from .normalization import Normalizer
from .resnet_gn import ResNet18GN
from .sampling import euler_sample, urflow_refine
from .time_embedding import TimeEmbedding
from .torchrl_flow import SUREFlowVelocityNetwork, make_flow_matching_policy
from .uncertainty import gate_horizon, sample_spread, select_candidates, step_logvar

__all__ = [
    "ActionDecoder",
    "CLIPTextEncoder",
    "ContextStack",
    "FCM",
    "FlowTokenizer",
    "GatedChunkWrapper",
    "LearnedTaskEncoder",
    "MGAD",
    "Mamba",
    "MambaBackbone",
    "MiniLMTextEncoder",
    "Normalizer",
    "PrecomputedTaskEncoder",
    "ResNet18GN",
    "StateEncoder",
    "SUREFlowActor",
    "SUREFlowConfig",
    "SUREFlowNetwork",
    "SUREFlowVelocityNetwork",
    "TaskEncoder",
    "TimeEmbedding",
    "URFlowHeads",
    "chunk_executor",
    "euler_sample",
    "gate_horizon",
    "make_flow_matching_policy",
    "make_task_encoder",
    "sample_spread",
    "select_candidates",
    "step_logvar",
    "urflow_refine",
]
