"""Hub: latest-frame-wins per subscriber (counts, not timings), resume, events."""

from __future__ import annotations

import asyncio

import numpy as np

from service.hub import Hub
from service.wire import PublishedFrame


def _f(seq: int) -> PublishedFrame:
    eye = np.tile(np.eye(3, dtype=np.float32), (22, 1, 1))
    return PublishedFrame(seq, eye, np.zeros(3), np.zeros((22, 3)), 0, 1, 2, 3, 4)


def test_slow_subscriber_does_not_hold_back_a_fast_one() -> None:
    async def main() -> None:
        hub = Hub(queue=4, resume_frames=0)
        fast, _ = hub.subscribe()
        slow, _ = hub.subscribe()
        got_fast: list[int] = []
        for seq in range(100):
            hub.publish(_f(seq))
            item = await fast.next()  # the fast client takes each frame as it comes
            assert isinstance(item, PublishedFrame)
            got_fast.append(item.seq)
        assert got_fast == list(range(100))
        assert fast.stats.dropped == 0
        # The slow client never read: it holds only the newest 4 frames, 96 were counted as drops.
        assert slow.queued == 4 and slow.max_queued == 4
        assert slow.stats.dropped == 96 and hub.dropped == 96
        rest = [await slow.next() for _ in range(4)]
        assert [f.seq for f in rest if isinstance(f, PublishedFrame)] == [96, 97, 98, 99]

    asyncio.run(main())


def test_resume_replays_buffered_frames_and_counts_the_missed() -> None:
    async def main() -> None:
        hub = Hub(queue=4, resume_frames=10)
        for seq in range(30):
            hub.publish(_f(seq))
        sub, report = hub.subscribe(from_seq=25)
        assert report == {"requested": 25, "first_seq": 25, "missed": 0}
        seqs = []
        for _ in range(5):
            item = await sub.next()
            assert isinstance(item, PublishedFrame)
            seqs.append(item.seq)
        assert seqs == [25, 26, 27, 28, 29]
        # Older than the buffer (it holds 20..29): the client learns how many are gone.
        _, old = hub.subscribe(from_seq=12)
        assert old["first_seq"] == 20 and old["missed"] == 8
        sub2, report2 = hub.subscribe(from_seq=3)
        assert sub2.queued == 10 and report2["missed"] == 17  # whole buffer fits, then shrinks

    asyncio.run(main())


def test_events_go_first_and_close_ends_the_stream() -> None:
    async def main() -> None:
        hub = Hub(queue=2)
        sub, _ = hub.subscribe()
        hub.publish(_f(0))
        hub.broadcast({"type": "status", "state": "tracking_lost"})
        first = await sub.next()
        assert isinstance(first, dict) and first["state"] == "tracking_lost"
        assert isinstance(await sub.next(), PublishedFrame)
        hub.close()
        assert await sub.next() is None

    asyncio.run(main())
