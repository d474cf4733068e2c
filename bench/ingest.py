"""Ingest benchmark: how many samples/s one source parses and assembles on one core, and the
latency the 30 Hz frame assembler adds at device rates (90 Hz and 1 kHz, jittered).

    .venv/bin/python bench/ingest.py [--seconds 20] [--seed 0]

Throughput: wire bytes (serial COBS frames, $POSE text lines, HID/USB payloads) → protocol parser
(drivers.protocol) → SampleValidator → FrameAssembler.push, timed with perf_counter on one thread.
Latency, on a simulated clock (deterministic for the seed): receive time = device time + 2 ms
transport + exponential jitter (mean `--jitter-ms`); the assembler maps device time back with its
clock estimator. `emit_after_grid_ms` = t_assembled − t_grid (how old the frame's instant is when
the frame exists: the resampling delay); `capture_to_emit_ms` = t_assembled − t_capture.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import numpy as np

from drivers.assembler import FrameAssembler
from drivers.base import Role, SourceStatus, TrackerSample
from drivers.protocol import (
    FrameDeframer,
    LineDeframer,
    PosePayload,
    ProtocolError,
    encode_frame,
    encode_text,
    pack_pose,
    unpack_pose,
)
from drivers.validate import SampleValidator

MS = 1_000_000


def make_payloads(seconds: float, rate: int, phase_us: int = 0) -> list[PosePayload]:
    out = []
    for i in range(int(seconds * rate)):
        t = i / rate
        for sensor in range(3):
            h = 0.3 * math.sin(t + sensor)
            out.append(
                PosePayload(
                    1_000 + phase_us + i * 1_000_000 // rate,
                    i % 256,
                    sensor,
                    0,
                    (math.sin(t), 1.5, t),
                    (0.0, math.sin(h), 0.0, math.cos(h)),
                )
            )
    return out


def receive_times(payloads: list[PosePayload], jitter_ms: float, seed: int) -> list[int]:
    """FIFO receive times: device time + 2 ms + exponential jitter."""
    rng = np.random.default_rng(seed)
    jit = (
        rng.exponential(jitter_ms * MS, size=len(payloads))
        if jitter_ms > 0
        else np.zeros(len(payloads))
    )
    t, out = 0, []
    for p, j in zip(payloads, jit, strict=True):
        t = max(t, 5_000 * MS + p.device_time_us * 1000 + 2 * MS + int(j))
        out.append(t)
    return out


def throughput(payloads: list[PosePayload], wire: str) -> dict[str, float]:
    """Samples/s for parse only, and parse + validate + assemble, on this thread."""
    if wire == "cobs":
        data = b"".join(encode_frame(pack_pose(p)) for p in payloads)
    elif wire == "text":
        data = b"".join(encode_text(p) for p in payloads)
    else:
        reports = [pack_pose(p) for p in payloads]
    chunk = 4096  # a typical serial read

    def parse() -> list[PosePayload]:
        if wire == "cobs":
            deframer = FrameDeframer()
            out = []
            for k in range(0, len(data), chunk):
                out += [
                    unpack_pose(x)
                    for x in deframer.feed(data[k : k + chunk])
                    if not isinstance(x, ProtocolError)
                ]
            return out
        if wire == "text":
            lines = LineDeframer()
            out = []
            for k in range(0, len(data), chunk):
                out += [x for x in lines.feed(data[k : k + chunk]) if isinstance(x, PosePayload)]
            return out
        return [unpack_pose(r) for r in reports]

    t0 = time.perf_counter()
    parsed = parse()
    t_parse = time.perf_counter() - t0
    assert len(parsed) == len(payloads), (wire, len(parsed))

    times = receive_times(payloads, 0.0, 0)
    t0 = time.perf_counter()
    parsed = parse()
    validator = SampleValidator(SourceStatus())
    asm = FrameAssembler()
    frames = 0
    for p, t in zip(parsed, times, strict=True):
        s = validator.accept(p, t)
        if s is not None:
            frames += len(asm.push(s))
    t_all = time.perf_counter() - t0
    assert frames > 0 and asm.stats.accepted == len(payloads)
    return {
        "parse_samples_per_s": len(payloads) / t_parse,
        "parse_validate_assemble_samples_per_s": len(payloads) / t_all,
    }


def assemble_only(payloads: list[PosePayload]) -> float:
    times = receive_times(payloads, 1.0, 0)
    samples = [
        TrackerSample(
            role=Role(p.sensor),
            t_host_ns=t,
            position=np.array(p.position),
            orientation=np.array(p.orientation),
            t_device_us=p.device_time_us,
            seq=p.seq,
        )
        for p, t in zip(payloads, times, strict=True)
    ]
    asm = FrameAssembler()
    t0 = time.perf_counter()
    for s in samples:
        asm.push(s)
    return len(samples) / (time.perf_counter() - t0)


def latency(rate: int, seconds: float, jitter_ms: float, seed: int) -> dict[str, float]:
    """Pooled over 10 device-clock phases against the host grid (a real device's is arbitrary)."""
    after_grid: list[float] = []
    after_capture: list[float] = []
    push_s: list[float] = []
    for k in range(10):
        phase_us = k * 1_000_000 // rate // 10
        payloads = make_payloads(seconds / 10, rate, phase_us)
        times = receive_times(payloads, jitter_ms, seed + k)
        validator = SampleValidator(SourceStatus())
        asm = FrameAssembler()
        for p, t in zip(payloads, times, strict=True):
            s = validator.accept(p, t)
            if s is None:
                continue
            t0 = time.perf_counter()
            frames = asm.push(s)
            push_s.append(time.perf_counter() - t0)
            for f in frames:
                after_grid.append((f.t_assembled_ns - f.t_grid_ns) / MS)
                after_capture.append((f.t_assembled_ns - f.t_capture_ns) / MS)
    g, c = np.array(after_grid), np.array(after_capture)
    return {
        "rate_hz": rate,
        "jitter_mean_ms": jitter_ms,
        "frames": len(g),
        "emit_after_grid_ms_median": float(np.median(g)),
        "emit_after_grid_ms_p99": float(np.percentile(g, 99)),
        "capture_to_emit_ms_median": float(np.median(c)),
        "capture_to_emit_ms_p99": float(np.percentile(c, 99)),
        "push_us_median": float(np.median(push_s) * 1e6),
        "push_us_p99": float(np.percentile(push_s, 99) * 1e6),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per case")
    ap.add_argument("--jitter-ms", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    thr_payloads = make_payloads(args.seconds / 2, 1000)
    result = {
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "threads": 1,
        "throughput": {w: throughput(thr_payloads, w) for w in ("hid", "cobs", "text")},
        "assemble_only_samples_per_s": assemble_only(thr_payloads),
        "latency": [latency(r, args.seconds, args.jitter_ms, args.seed) for r in (90, 1000)],
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
