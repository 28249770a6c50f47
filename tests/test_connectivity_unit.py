"""Hand-computed and brute-force checks of `shield/constraints/connectivity.py`: the
spanning forest, graph connectivity, critical edges, the joint requirement and its
pull-back, and the decentralized rows."""

from __future__ import annotations
