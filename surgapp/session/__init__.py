"""Sessions: a TOML file (``sessions/NAME.toml``) validated into a SessionConfig, a runner that records it,
the run folders it leaves (``runs``), progress reporting, the clocks, and sweeps of independent units.

Names are loaded on first use, so ``import surgapp.session.clock`` does not import the runner.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "SessionConfig": "surgapp.session.config", "find_session": "surgapp.session.config",
    "load_session": "surgapp.session.config", "parse_override": "surgapp.session.config",
    "RunOutcome": "surgapp.session.runner", "run_session": "surgapp.session.runner",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'surgapp.session' has no attribute {name!r}")
