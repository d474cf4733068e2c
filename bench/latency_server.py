"""A real `s2stream serve` for bench/latency.py, run from a given source tree and watched via /proc.

The server runs this interpreter (so this virtual environment's packages) with the source tree as
its working folder and first on PYTHONPATH, so `DIR` can be a `git worktree` of another commit.
Its settings come from S2STREAM_* variables: the common ones from the bench, and `env` (keys a
server of that tree knows: an older one refuses to start on a key it does not know).
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from service.client import RestClient

MAIN = "import sys; from service.cli import main; sys.exit(main(sys.argv[1:]))"
CLK_TCK = os.sysconf("SC_CLK_TCK")
START_TIMEOUT_S = 180.0


@dataclass(frozen=True)
class ServerSpec:
    label: str  # "new" or "baseline"
    source: Path  # the source tree it runs from
    env: dict[str, str] = field(default_factory=dict)  # settings of this server only


class Server:
    """`with Server(...) as srv:` starts it and waits until it answers; leaving stops it."""

    def __init__(
        self,
        spec: ServerSpec,
        *,
        checkpoint: Path | None,
        data_dir: Path,
        log: Path,
        start_timeout_s: float = START_TIMEOUT_S,
    ) -> None:
        """`checkpoint` None: random weights (`--untrained`, seeded alike in every server)."""
        self.spec, self.checkpoint, self.data_dir, self.log = spec, checkpoint, data_dir, log
        self.start_timeout_s = start_timeout_s
        self.port = _free_port()
        self.rest = RestClient(f"http://127.0.0.1:{self.port}", timeout_s=60.0)
        self._proc: subprocess.Popen[bytes] | None = None

    @property
    def pid(self) -> int:
        if self._proc is None:
            raise RuntimeError("the server is not running")
        return self._proc.pid

    def __enter__(self) -> Server:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            [str(self.spec.source), *filter(None, [os.environ.get("PYTHONPATH")])]
        )
        env.update(S2STREAM_DATA_DIR=str(self.data_dir), S2STREAM_MAX_SESSIONS="16")
        env.update(self.spec.env)
        model = (
            ["--untrained"] if self.checkpoint is None else ["--checkpoint", str(self.checkpoint)]
        )
        with self.log.open("wb") as out:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", MAIN, "serve", *model, "--port", str(self.port)],
                cwd=self.spec.source,
                env=env,
                stdout=out,
                stderr=subprocess.STDOUT,
            )  # fmt: skip
        try:
            self._wait_healthy()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)

    def _wait_healthy(self) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            try:
                self.rest.request("GET", "/healthz")
                return
            except OSError:
                proc = self._proc
                if proc is None or proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(
                        f"the {self.spec.label} server ({self.spec.source}) did not start; "
                        f"its log ends:\n{_tail(self.log)}"
                    ) from None
                time.sleep(0.2)

    def status(self) -> dict[str, Any]:
        result: dict[str, Any] = self.rest.request("GET", "/v1/status")
        return result

    def metrics_text(self) -> str:
        import urllib.request

        with urllib.request.urlopen(self.rest.base + "/metrics", timeout=30) as resp:
            return str(resp.read().decode())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _tail(path: Path, lines: int = 15) -> str:
    with contextlib.suppress(OSError):
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    return "(no log)"


def process_cpu_s(pid: int) -> float:
    """User plus system CPU seconds of the whole process."""
    return _stat_cpu_s(Path(f"/proc/{pid}/stat").read_text())


def thread_cpu_s(pid: int) -> dict[int, tuple[str, float]]:
    """Thread id → (thread name, CPU seconds) for every thread alive now."""
    out: dict[int, tuple[str, float]] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError, ValueError):
            text = (task / "stat").read_text()
            name = text[text.index("(") + 1 : text.rindex(")")]
            out[int(task.name)] = (name, _stat_cpu_s(text))
    return out


def _stat_cpu_s(stat: str) -> float:
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime
