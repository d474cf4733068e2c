"""`s2stream record`, `s2stream replay` and `s2stream data to-recording`.

s2stream record hid://1209:0007 --out session.mcap --duration 30
s2stream replay session.mcap --as serial --speed 1 --loop      # prints the pty to open
s2stream replay session.mcap --as hid                          # plays into the real driver
s2stream data to-recording 02_01.amc.gz --asf 02.asf --out walk.mcap --rate 90 --noise 0.002
s2stream data to-recording walk.bvh --out walk-head-loss.mcap --bursts head:0.5@2
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from service import __version__

if TYPE_CHECKING:
    from drivers.base import SourceStatus, TrackerSource
    from replay.player import Player
    from replay.recorder import Recorder
    from replay.source import ReplaySource


def register(sub: argparse._SubParsersAction) -> None:
    rec = sub.add_parser(
        "record",
        help="record a tracker source to an MCAP file",
        description="Read a tracker source (hid://, serial://, usb://, replay://), assemble its "
        "samples onto the 30 Hz grid and record raw samples, assembler ticks and frames to MCAP "
        "(readable in Foxglove Studio). Stops after --duration, on Ctrl-C or SIGTERM. Progress "
        "goes to stderr about once a second; a one-line JSON summary to stdout at the end.",
    )
    rec.add_argument("url", metavar="URL", help="source URL, e.g. hid://1209:0007")
    rec.add_argument("--out", type=Path, required=True, help="output recording (.mcap)")
    rec.add_argument("--duration", type=_positive, default=None, help="seconds to record")
    rec.set_defaults(func=run_record)

    rep = sub.add_parser(
        "replay",
        help="play a recording through a fake HID, serial or USB device",
        description="Play a recording's raw samples into a fake device at --speed. For serial, "
        "a pty is created and its path printed: open it with serial://PATH?protocol=…. For hid, "
        "where /dev/uhid is writable and hid-tools is installed, a real kernel HID device is "
        "created (its hid:// URL is printed; any process can open it); otherwise, and for usb, "
        "the fake device lives in this process, so the real driver reads it here and a summary "
        "is printed.",
    )
    rep.add_argument("file", type=Path, metavar="FILE", help="recording (.mcap)")
    rep.add_argument("--as", dest="kind", choices=("hid", "serial", "usb"), required=True)
    rep.add_argument("--speed", type=_non_negative, default=1.0, help="0 = as fast as possible")
    rep.add_argument("--loop", action="store_true", help="repeat until interrupted")
    rep.add_argument("--protocol", choices=("cobs", "text"), default="cobs", help="serial only")
    rep.add_argument("--seed", type=int, default=0, help="seed for --jitter/--drop")
    rep.add_argument("--jitter", type=_non_negative, default=0.0, help="pacing jitter, ms")
    rep.add_argument("--drop", type=_non_negative, default=0.0, help="drop probability")
    rep.add_argument("--duration", type=_positive, default=None, help="stop after seconds")
    rep.set_defaults(func=run_replay)


def register_data_commands(cmds: argparse._SubParsersAction) -> None:
    """`s2stream data to-recording` (added to the `data` group by service/cli/data.py)."""
    p = cmds.add_parser(
        "to-recording",
        help="make a tracker recording (.mcap) from a mocap file",
        description="Retarget a mocap file onto SMPL-22 and write what head and wrist trackers "
        "would have sent: device-rate samples with optional noise, receive jitter, "
        "dropouts (seeded) and bursts of silence, the assembled frames, and the ground-truth "
        "SMPL motion.",
    )
    p.add_argument("file", type=Path, metavar="FILE", help="mocap file: .bvh[.gz], .amc[.gz], .npz")
    p.add_argument("--asf", type=Path, default=None, help="ASF skeleton of an .amc file")
    p.add_argument("--out", type=Path, required=True, help="output recording (.mcap)")
    p.add_argument("--rate", type=_positive, default=90.0, help="device rate, Hz (default 90)")
    p.add_argument("--noise", type=_non_negative, default=0.0, help="position noise σ, metres")
    p.add_argument("--rot-noise", type=_non_negative, default=0.0, help="rotation noise σ, deg")
    p.add_argument("--jitter", type=_non_negative, default=0.0, help="receive jitter, ms")
    p.add_argument("--latency", type=_non_negative, default=2.0, help="transport latency, ms")
    p.add_argument("--dropouts", type=_non_negative, default=0.0, help="sample loss probability")
    p.add_argument(
        "--bursts",
        action="append",
        default=[],
        metavar="ROLE:WIDTH@PERIOD[+START]",
        help="a tracker silent (no samples) for WIDTH s every PERIOD s from START s (default 1), "
        "in clip time, e.g. head:0.5@2 or left_hand:0.2@2+0; ROLE: head, left_hand (left), "
        "right_hand (right); repeatable",
    )
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run_to_recording)


def _positive(text: str) -> float:
    value = _non_negative(text)
    if value == 0:
        raise argparse.ArgumentTypeError("must be > 0")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be ≥ 0, got {text}")
    return value


# --- record -------------------------------------------------------------------------------------


def run_record(args: argparse.Namespace) -> int:
    from drivers.registry import open_source
    from replay import source as replay_source
    from replay.recorder import Recorder
    from replay.schemas import SessionMeta

    src = open_source(args.url)
    incomplete = None
    if isinstance(src, replay_source.ReplaySource):  # a broken one: one line, before any output
        incomplete = _check_recording(src.options.path)
    meta = SessionMeta(software_version=__version__, source_url=args.url)
    progress = _Progress(sys.stderr)
    with Recorder(args.out, meta) as recorder:
        summary = asyncio.run(
            _record(src, recorder, args.duration, replay_source.ReplaySource, progress)
        )
    summary["recording"] = recorder.status.as_dict()
    print(json.dumps(summary))
    if incomplete is not None:
        print(f"s2stream: error: {incomplete.replace('played', 'recorded')}", file=sys.stderr)
        return 1
    return 0 if recorder.status.error is None else 1


class _Progress:
    """Samples, rate and elapsed time on stderr about once a second: one line rewritten in place
    on a terminal, plain lines otherwise (logs, pipes)."""

    def __init__(self, stream: TextIO, every_s: float = 1.0) -> None:
        self.stream, self.every_s = stream, every_s
        self.tty = stream.isatty()
        self.connected = False  # ever, while recording: closing the source clears its flag
        self._last = (0.0, 0)  # (elapsed, samples) at the previous line

    def show(self, status: SourceStatus, elapsed: float, stopped: str | None = None) -> None:
        self.connected |= status.connected or status.samples > 0
        if stopped is None:
            dt, dn = elapsed - self._last[0], status.samples - self._last[1]
            line = f"recording: {status.samples} samples, {dn / max(dt, 1e-9):.0f} Hz, "
            line += f"{elapsed:.1f} s"
        else:
            line = f"recorded: {status.samples} samples, "
            line += f"{status.samples / max(elapsed, 1e-9):.0f} Hz, {elapsed:.1f} s ({stopped})"
        self._last = (elapsed, status.samples)
        end = "\n" if stopped is not None or not self.tty else ""
        self.stream.write(("\r\x1b[K" if self.tty else "") + line + end)
        self.stream.flush()

    async def run(self, status: SourceStatus, started: float) -> None:
        while True:
            await asyncio.sleep(self.every_s)
            self.show(status, time.monotonic() - started)


async def _record(
    src: TrackerSource,
    recorder: Recorder,
    duration: float | None,
    replay_cls: type[ReplaySource],
    progress: _Progress,
) -> dict[str, Any]:
    from drivers.assembler import FrameAssembler
    from drivers.pump import pump

    asm = FrameAssembler()
    # A recorded-clock replay carries its own ticks; live sources get ticks from the wall clock.
    recorded = src if isinstance(src, replay_cls) and src.clock == "recorded" else None
    async with src:
        inputs = recorded.inputs() if recorded is not None else src
        started = time.monotonic()
        task = asyncio.ensure_future(
            pump(
                inputs,
                asm,
                lambda f: None,
                recorder=recorder,
                tick_s=None if recorded is not None else 0.02,
            )
        )
        ticker = asyncio.ensure_future(progress.run(src.status, started))
        stopped = await _until(task, duration)
        ticker.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await ticker
        elapsed = time.monotonic() - started
        # The source's state as recording ended: leaving `async with` closes it (disconnected).
        source = src.status.as_dict()
        progress.show(src.status, elapsed, stopped)
    return {
        "source": source,
        "connected_during_recording": progress.connected,
        "samples": src.status.samples,
        "duration_s": round(elapsed, 3),
        "rate_hz": round(src.status.samples / max(elapsed, 1e-9), 1),
        "stopped": stopped,
        "frames": asm.stats.frames,
        "invalid_frames": asm.stats.invalid_frames,
    }


async def _until(task: asyncio.Future, duration: float | None) -> str:
    """Wait for `task`; cancel it after `duration` seconds or on SIGINT/SIGTERM. Returns why it
    stopped: "source ended", "duration" or "signal"."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    waiter = asyncio.ensure_future(stop.wait())
    done, _ = await asyncio.wait(
        {task, waiter}, timeout=duration, return_when=asyncio.FIRST_COMPLETED
    )
    waiter.cancel()
    if task not in done:
        task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    return "source ended" if task in done else "signal" if waiter in done else "duration"


# --- replay -------------------------------------------------------------------------------------


def _check_recording(path: Path) -> str | None:
    """ValueError (one line, exit 2) for a recording that cannot be played; the reason a
    readable one is cut short (its prefix plays, then the command exits 1), else None."""
    from replay.reader import check_playable

    check = check_playable(path)
    if check.complete:
        return None
    return f"{path} is incomplete ({check.error}): only its first {check.samples} samples played"


def _finish(player: Any, incomplete: str | None) -> int:
    """The exit status once played: a player fault raises (one line), a cut-short file is 1."""
    if player.error is not None:
        raise player.error
    if incomplete is not None:
        print(f"s2stream: error: {incomplete}", file=sys.stderr)
        return 1
    return 0


def run_replay(args: argparse.Namespace) -> int:
    from replay.player import PlayerOptions

    if not args.file.is_file():
        raise FileNotFoundError(f"recording {args.file} does not exist")
    if args.drop >= 1:
        raise ValueError(f"--drop must be < 1, got {args.drop}")
    incomplete = _check_recording(args.file)
    opts = PlayerOptions(
        speed=args.speed, loop=args.loop, seed=args.seed, jitter_ms=args.jitter, drop=args.drop
    )
    if args.kind == "serial":
        return _finish(_replay_serial(args, opts), incomplete)
    if args.kind == "hid":
        from replay.uhid_device import uhid_unavailable_reason

        reason = uhid_unavailable_reason()
        if reason is None:
            return _finish(_replay_uhid(args, opts), incomplete)
        print(
            f"uhid unavailable ({reason}): using the in-process fake hidapi device", file=sys.stderr
        )
    summary, player = asyncio.run(_replay_in_process(args, opts))
    print(json.dumps(summary))
    return _finish(player, incomplete)


def _replay_serial(args: argparse.Namespace, opts: Any) -> Player:
    from replay.fake_serial import PtyPair
    from replay.player import SerialSink

    with PtyPair() as pair:
        print(f"serial://{pair.path}?protocol={args.protocol}", flush=True)
        return _play_until_done(args, opts, SerialSink(pair, args.protocol))


def _replay_uhid(args: argparse.Namespace, opts: Any) -> Player:
    from replay.uhid_device import UhidSink

    vid, pid = 0x1209, 0x0001  # pid.codes test ids: no profile, identity transform
    with UhidSink(vid, pid) as sink:
        print(f"hid://{vid:04x}:{pid:04x}", flush=True)
        return _play_until_done(args, opts, sink)


def _play_until_done(args: argparse.Namespace, opts: Any, sink: Any) -> Player:
    """Plays into a device other processes open; summary on stderr (stdout carries the URL)."""
    from replay.player import Player

    player = Player(args.file, sink, opts).start()
    deadline = None if args.duration is None else time.monotonic() + args.duration
    try:
        while not player.join(0.2):
            if deadline is not None and time.monotonic() >= deadline:
                break
    except KeyboardInterrupt:
        pass
    player.stop()
    player.join(2)
    print(
        json.dumps({"sent": player.sent, "dropped": player.dropped, "passes": player.passes}),
        file=sys.stderr,
    )
    return player


async def _replay_in_process(args: argparse.Namespace, opts: Any) -> tuple[dict, Player]:
    from drivers.assembler import FrameAssembler
    from drivers.pump import pump
    from drivers.registry import open_source
    from replay.fake_hid import FakeHidApi, FakeHidDevice
    from replay.fake_usb import FakeUsbBackend, FakeUsbDevice
    from replay.player import HidSink, Player, Sink, UsbSink

    vid, pid = 0x1209, 0x0001  # pid.codes test ids: no profile, identity transform
    sink: Sink
    if args.kind == "hid":
        hid_dev = FakeHidDevice(vid, pid, serial="REPLAY")
        src = open_source(f"hid://{vid:04x}:{pid:04x}", hid_module=FakeHidApi([hid_dev]))
        sink = HidSink(hid_dev)
    else:
        usb_dev = FakeUsbDevice(vid, pid, serial="REPLAY")
        src = open_source(f"usb://{vid:04x}:{pid:04x}", usb_backend=FakeUsbBackend([usb_dev]))
        sink = UsbSink(usb_dev)
    asm = FrameAssembler()
    player = Player(args.file, sink, opts)
    async with src:
        player.start()
        task = asyncio.ensure_future(pump(src, asm, lambda f: None, tick_s=0.02))
        await _until(asyncio.ensure_future(_played_and_drained(player, src)), args.duration)
        player.stop()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    summary = {
        "sent": player.sent,
        "dropped": player.dropped,
        "passes": player.passes,
        "source": src.status.as_dict(),
        "frames": asm.stats.frames,
        "invalid_frames": asm.stats.invalid_frames,
    }
    return summary, player


async def _played_and_drained(player: Any, src: Any, timeout_s: float = 2.0) -> None:
    """Until the player has finished and the driver has taken (or faulted) all it sent."""
    await asyncio.to_thread(player.join)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if src.status.samples + sum(src.status.errors.values()) >= player.sent:
            return
        await asyncio.sleep(0.01)


# --- data to-recording --------------------------------------------------------------------------


def run_to_recording(args: argparse.Namespace) -> int:
    from replay.convert import Burst, ConvertOptions, convert_file

    if args.out.suffix != ".mcap":
        raise ValueError(f"{args.out}: the recording must be an .mcap file")
    # Parsed here, not by argparse, so a bad spec is one `s2stream: error:` line (exit 2).
    bursts = tuple(Burst.parse(text) for text in args.bursts)
    opts = ConvertOptions(
        rate_hz=args.rate,
        position_noise_m=args.noise,
        rotation_noise_deg=args.rot_noise,
        jitter_ms=args.jitter,
        latency_ms=args.latency,
        dropout=args.dropouts,
        seed=args.seed,
        bursts=bursts,
    )
    res = convert_file(args.file, args.out, opts, asf=args.asf, version=__version__)
    silenced = f", {res.silenced} of them in bursts" if bursts else ""
    print(
        f"{args.out}: {res.samples} samples ({res.dropped} dropped{silenced}) at {args.rate:g} Hz, "
        f"{res.frames} frames, {res.ground_truth} ground-truth poses, {res.duration_s:.2f} s"
    )
    return 0
