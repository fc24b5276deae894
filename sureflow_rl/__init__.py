"""sureflow_rl: SUREFlow as TorchRL building blocks.

SUREFlow: State-space Uncertainty-aware REsidual Flow matching.
"""
from __future__ import annotations

__version__ = "0.1.0"
