"""Training objectives."""
from __future__ import annotations

from .urflow import URFlowLoss

__all__ = ["URFlowLoss"]
