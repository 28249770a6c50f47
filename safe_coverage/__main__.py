"""`python -m safe_coverage`: the `safe-coverage` command line."""

from __future__ import annotations

from .cli import main

raise SystemExit(main())
