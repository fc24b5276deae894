"""sureflow_rl: SUREFlow (State-space Uncertainty-aware REsidual Flow matching) as TorchRL building blocks."""
from __future__ import annotations

__version__ = "0.1.0"
