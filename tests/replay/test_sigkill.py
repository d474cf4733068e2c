"""A recording killed with SIGKILL mid-write is readable up to its last second."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from replay.reader import read_recording

CHILD = Path(__file__).with_name("sigkill_child.py")
REPO = Path(__file__).resolve().parents[2]


def _spawn(out: Path, mode: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, str(CHILD), str(out), mode], stdout=subprocess.PIPE, text=True, env=env
    )


def test_busy_recording_killed_loses_at_most_the_last_second(tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    child = _spawn(out, "busy")
    assert child.stdout is not None
    progress: list[tuple[int, float]] = []
    try:
        for line in child.stdout:
            _, n, t = line.split()
            progress.append((int(n), float(t)))
            if progress[-1][1] - progress[0][1] >= 1.5:  # 1.5 s of continuous writing
                break
    finally:
        killed_at = time.monotonic()
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL
    rec = read_recording(out)
    assert not rec.complete and rec.error is not None
    got = len(rec.samples)
    # Everything reported written more than one second before the kill must be there…
    safe = max(n for n, t in progress if t <= killed_at - 1.0)
    assert got >= safe > 0
    # …and what was recovered is exactly the first `got` samples, in order, nothing invented.
    assert got <= progress[-1][0] + 50
    assert [s.t_host_ns for s in rec.samples] == [i * 1_000_000 for i in range(got)]


def test_idle_recording_is_flushed_by_the_timer(tmp_path: Path) -> None:
    out = tmp_path / "idle.mcap"
    child = _spawn(out, "idle")
    assert child.stdout is not None
    try:
        line = child.stdout.readline()
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert line.split() == ["flushed", "200"]
    rec = read_recording(out)
    assert not rec.complete
    assert len(rec.samples) == 200
    assert rec.session is not None and rec.session.software_version == "test"
