"""safe-coverage: safe multi-agent RL for multi-UAV dynamic coverage on TorchRL."""

from __future__ import annotations

__version__ = "0.1.0"
