"""CLI: to-recording → record replay:// → same frames; replay --as usb|serial via the drivers."""

from __future__ import annotations

import asyncio
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import replay.source  # noqa: F401  (registers replay://)
from drivers.base import SourceStatus
from drivers.registry import open_source
from replay.reader import read_recording
from service.cli import main
from service.cli.record import _Progress

REPO = Path(__file__).resolve().parents[2]
CMU = REPO / "assets" / "cmu"


@pytest.fixture(scope="module")
def walk(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "walk.mcap"
    code = main(
        [
            "data",
            "to-recording",
            str(CMU / "02_01.amc.gz"),
            "--asf",
            str(CMU / "02.asf"),
            "--out",
            str(out),
            "--rate",
            "90",
            "--noise",
            "0.002",
            "--jitter",
            "2",
            "--dropouts",
            "0.01",
            "--seed",
            "5",
        ]
    )
    assert code == 0
    return out


def test_to_recording_then_record_the_replay(walk: Path, tmp_path: Path, capsys) -> None:
    capsys.readouterr()
    again = tmp_path / "again.mcap"
    assert main(["record", f"replay://{walk}?speed=0", "--out", str(again)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["recording"]["state"] == "closed"
    assert summary["stopped"] == "source ended" and summary["connected_during_recording"]
    first, second = read_recording(walk), read_recording(again)
    assert summary["source"]["samples"] == len(first.samples) == len(second.samples)
    assert len(second.frames) == len(first.frames) > 80
    for a, b in zip(first.frames, second.frames, strict=True):
        assert a.positions.tobytes() == b.positions.tobytes() and a.index == b.index


def test_replay_as_usb_runs_the_real_driver(walk: Path, capsys) -> None:
    capsys.readouterr()
    assert main(["replay", str(walk), "--as", "usb", "--speed", "0"]) == 0
    out = json.loads(capsys.readouterr().out)
    n = len(read_recording(walk).samples)
    assert out["sent"] == out["source"]["samples"] == n
    assert sum(out["source"]["errors"].values()) == 0


def test_replay_as_serial_prints_a_pty_another_process_reads(walk: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [
        sys.executable,
        "-c",
        "import sys; from service.cli import main; sys.exit(main())",
        "replay",
        str(walk),
        "--as",
        "serial",
        "--protocol",
        "text",
        "--speed",
        "4",
    ]
    child = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    try:
        assert child.stdout is not None
        url = child.stdout.readline().strip()
        assert url.startswith("serial://") and url.endswith("protocol=text")

        async def read(n: int) -> list:
            src = open_source(url)
            got = []
            async with src:
                async with asyncio.timeout(20):
                    async for s in src:
                        got.append(s)
                        if len(got) == n:
                            break
            return got

        got = asyncio.run(read(60))
        assert len(got) == 60 and len({s.role for s in got}) == 3
    finally:
        child.kill()
        child.wait()


def test_cli_errors_are_one_line(tmp_path: Path, capsys) -> None:
    assert main(["replay", str(tmp_path / "none.mcap"), "--as", "hid"]) == 2
    assert "none.mcap" in capsys.readouterr().err
    assert (
        main(["data", "to-recording", str(CMU / "02_01.amc.gz"), "--out", str(tmp_path / "x.npz")])
        == 2
    )
    assert ".mcap" in capsys.readouterr().err


def test_record_a_live_looping_source_for_a_duration(walk: Path, tmp_path: Path, capsys) -> None:
    capsys.readouterr()
    out = tmp_path / "live.mcap"
    url = f"replay://{walk}?clock=live&speed=1&loop=1"
    assert main(["record", url, "--out", str(out), "--duration", "0.5"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    rec = read_recording(out)
    assert rec.complete and summary["recording"]["state"] == "closed"
    assert len(rec.samples) == summary["source"]["samples"] == summary["samples"] > 0
    assert rec.session is not None and rec.session.source_url == url
    # The state as recording ended, not after the source was closed (which disconnects it).
    assert summary["source"]["connected"] is True and summary["connected_during_recording"]
    assert summary["stopped"] == "duration"
    assert summary["duration_s"] > 0 and summary["rate_hz"] > 0
    # stderr is not a terminal here: plain progress lines, the last one the final tally.
    lines = captured.err.splitlines()
    assert "\r" not in captured.err and lines
    assert lines[-1].startswith(f"recorded: {summary['samples']} samples, ")
    assert lines[-1].endswith("s (duration)")


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("tty", [True, False])
def test_record_progress_rewrites_one_line_on_a_terminal(tty: bool) -> None:
    stream = _Terminal() if tty else io.StringIO()
    progress = _Progress(stream)
    status = SourceStatus(connected=True)
    for n in (90, 180):
        status.samples = n
        progress.show(status, n / 90)
    status.connected = False  # a device that went away before the end still counts
    progress.show(status, 2.5, "signal")
    text = stream.getvalue()
    expected = [
        "recording: 90 samples, 90 Hz, 1.0 s",
        "recording: 180 samples, 90 Hz, 2.0 s",
        "recorded: 180 samples, 72 Hz, 2.5 s (signal)",
    ]
    if tty:
        assert text == "".join(f"\r\x1b[K{line}" for line in expected) + "\n"
    else:
        assert text.splitlines() == expected
    assert progress.connected


def test_to_recording_bursts(tmp_path: Path, capsys) -> None:
    out = tmp_path / "bursts.mcap"
    walk = [str(CMU / "02_01.amc.gz"), "--asf", str(CMU / "02.asf"), "--out", str(out)]
    args = ["data", "to-recording", *walk, "--bursts", "head:0.5@2", "--bursts", "left:0.2@1+0"]
    assert main(args) == 0
    assert "of them in bursts" in capsys.readouterr().out
    rec = read_recording(out)
    assert rec.session is not None
    assert rec.session.config["converter"]["bursts"] == ["head:0.5@2+1", "left_hand:0.2@1+0"]
    for bad, why in (("head:0.5", "expected ROLE:WIDTH@PERIOD"), ("hips:1@2", "unknown role")):
        assert main(["data", "to-recording", *walk, "--bursts", bad]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("s2stream: error: bad burst") and why in err and "\n" not in err
