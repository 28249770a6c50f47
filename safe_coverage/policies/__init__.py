"""Non-learned controllers."""

from __future__ import annotations

from .gradient import GradientCoveragePolicy

__all__ = ["GradientCoveragePolicy"]
