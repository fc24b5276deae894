"""SUREFlow building blocks: plain ``nn.Module``s with tensor inputs, and the TensorDict actor."""
from __future__ import annotations

from .actor import SUREFlowActor
from .config import SUREFlowConfig
from .encoders import StateEncoder
from .fcm import FCM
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

__all__ = [
    "ActionDecoder",
    "CLIPTextEncoder",
    "ContextStack",
    "FCM",
    "FlowTokenizer",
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
    "TaskEncoder",
    "TimeEmbedding",
    "URFlowHeads",
    "euler_sample",
    "make_task_encoder",
    "urflow_refine",
]
