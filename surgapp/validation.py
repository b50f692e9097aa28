"""Small checks every layer shares (session files, devices, simulation, plugins): no layer imports another for them."""

from __future__ import annotations

import difflib
import json
from typing import Any


def nearest(name: str, valid: list[str]) -> str:
    """A ' (did you mean X?)' hint for an unknown key, or '' when nothing is close."""
    close = difflib.get_close_matches(name, valid, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""



def json_loads(text: str | bytes) -> Any:
    """``json.loads`` for files a user may hand us: ValueError, never RecursionError, for absurdly deep nesting,
    and for NaN / Infinity, which are not JSON (Python's json module accepts them)."""
    try:
        return json.loads(text, parse_constant=_refuse_constant)
    except RecursionError:
        raise ValueError("nested too deeply to be a file surgapp writes") from None


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number; write null for a missing value")
