"""Hand-computed checks of `shield/constraints/base.py`: the pair and per-agent forms
every builder inherits (joint rows, the decentralized split, local margins and
quadratics), `first_crossing` and the argument checks."""

from __future__ import annotations
