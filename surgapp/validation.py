"""Small checks every layer shares (session files, devices, simulation, plugins): no layer imports another for them."""

from __future__ import annotations

import difflib


def nearest(name: str, valid: list[str]) -> str:
    """A ' (did you mean X?)' hint for an unknown key, or '' when nothing is close."""
    close = difflib.get_close_matches(name, valid, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""
