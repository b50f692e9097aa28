"""Sessions: a TOML file (``sessions/NAME.toml``) validated into a SessionConfig, and a runner that records it."""

from surgapp.session.config import SessionConfig, find_session, load_session, parse_override
from surgapp.session.runner import RunOutcome, run_session

__all__ = ["SessionConfig", "RunOutcome", "find_session", "load_session", "parse_override", "run_session"]
