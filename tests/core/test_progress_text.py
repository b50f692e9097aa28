"""Text progress lines for runs without a terminal: phase start, message changes, rate limit, ETA, forwarding."""

from surgapp.session.progress_text import TextProgress


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class _Counting:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def total(self, n):
        self.calls.append(("total", n))

    def advance(self, k=1):
        self.calls.append(("advance", k))

    def message(self, text):
        self.calls.append(("message", text))


def test_lines_are_rate_limited_and_carry_counts_and_eta():
    lines, clock, inner = [], _Clock(), _Counting()
    p = TextProgress(lines.append, inner, interval_s=60.0, step=0.25, clock=clock)
    p.message("sampling")
    p.total(100)
    assert lines == ["sampling", "sampling: 0/100 (0%), 0m00s elapsed"]
    for _ in range(10):          # 10% in 10 s: under both the step and the interval, nothing written
        clock.t += 1.0
        p.advance()
    assert len(lines) == 2
    for _ in range(15):          # 25% reached at 25 s: one line, eta from the rate so far (75 s left)
        clock.t += 1.0
        p.advance()
    assert lines[-1] == "sampling: 25/100 (25%), 0m25s elapsed, eta 1m15s"
    clock.t += 61.0              # a slow unit: the interval forces a line
    p.advance()
    assert lines[-1].startswith("sampling: 26/100 (26%), 1m26s elapsed, eta ")
    p.message("sampling")        # an unchanged message writes nothing
    n = len(lines)
    p.message("sampling")
    assert len(lines) == n
    for _ in range(74):
        p.advance()
    assert lines[-1] == "sampling: 100/100 (100%), 1m26s elapsed"
    assert inner.calls[:2] == [("message", "sampling"), ("total", 100)]
    assert sum(1 for c in inner.calls if c[0] == "advance") == 100


def test_a_run_writes_its_progress_to_run_log(tmp_path):
    from pathlib import Path

    from surgapp.session.config import load_session
    from surgapp.session.runner import run_session
    sessions = Path(__file__).resolve().parents[2] / "sessions"
    outcome = run_session(load_session(sessions / "markers-sim.toml", ["params.max_frames=3"]), out=tmp_path / "run")
    assert outcome.status == "completed", outcome.error
    log = (tmp_path / "run" / "run.log").read_text()
    assert "progress: opening devices" in log and "progress: running" in log
