"""A headset-side app in miniature: stream our own head/hand poses in, read the full body back.

It creates an ingest session, sends 90 Hz head and controller poses on ITS OWN clock (here a
synthetic walk in Unity's left-handed convention, declared with transform=unity), and prints the
body the service returns, with the capture time mapped back onto the app's clock so an engine can
align and extrapolate.

    s2stream serve --untrained          # in another terminal
    python examples/headset_ingest.py --seconds 5
"""

from __future__ import annotations

import argparse
import asyncio
import math
import time

from service.client import IngestClient, PoseStream, RestClient


def app_clock_us() -> int:
    """The headset runtime's clock (its own epoch): the service maps it onto the host's."""
    return int(time.perf_counter() * 1e6) + 3_600_000_000


def walking_poses(t: float) -> dict[str, tuple[list[float], list[float]]]:
    """A slow walk along Unity's +Z (forward), hands swinging; quaternions (x, y, z, w)."""
    z = 0.6 * t
    swing = 0.15 * math.sin(2 * math.pi * t)
    bob = 0.02 * math.sin(4 * math.pi * t)
    return {
        "head": ([0.0, 1.62 + bob, z], [0.0, 0.0, 0.0, 1.0]),
        "left_hand": ([-0.22, 0.95, z + swing], [0.0, 0.0, 0.0, 1.0]),
        "right_hand": ([0.22, 0.95, z - swing], [0.0, 0.0, 0.0, 1.0]),
    }


async def run(args: argparse.Namespace) -> None:
    rest = RestClient(args.server, token=args.token)
    session = rest.create_session({"source": "ingest:", "name": "headset-example"})
    sid = session["id"]
    print(f"session {sid} (model {session['model']['name']}, untrained={session['untrained']})")
    try:
        async with (
            IngestClient(rest.ws_url(sid, "ingest"), token=args.token, transform="unity") as ing,
            PoseStream(rest.ws_url(sid), token=args.token, positions=True) as body,
        ):
            stop = asyncio.Event()

            async def send() -> None:
                t0 = time.perf_counter()
                while (t := time.perf_counter() - t0) < args.seconds:
                    await ing.send(app_clock_us(), walking_poses(t))
                    await asyncio.sleep(1 / 90)
                stop.set()

            async def receive() -> None:
                async for f in body:
                    if stop.is_set():
                        return
                    age_ms = (app_clock_us() * 1000 - (f.t_capture_app_ns or 0)) / 1e6
                    pelvis = f.joints[0] if f.joints is not None else f.root_translation
                    print(f"seq {f.seq:4d}  pelvis (world, Y up) {pelvis.round(3)}  "
                          f"pose age on the app clock {age_ms:6.1f} ms")  # fmt: skip

            await asyncio.gather(send(), receive())
    finally:
        rest.delete_session(sid)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--server", default="http://127.0.0.1:8000")
    p.add_argument("--token", default=None, help="admin token (creates the session and ingests)")
    p.add_argument("--seconds", type=float, default=5.0)
    asyncio.run(run(p.parse_args()))
