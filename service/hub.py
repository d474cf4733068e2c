"""`Hub`: one session's fan-out of published frames to its subscribers.

Each subscriber has a bounded queue; when it is full the OLDEST queued frame is dropped (the newest
frame wins, a live stream wants the present) and the drop is counted, so a slow client never delays
another nor grows memory. The hub also keeps the last `resume_frames` frames: a client that
reconnects with `?from_seq=N` first gets the buffered frames from N on (or is told how many it
missed). Events (state changes such as `tracking_lost`) go to every subscriber as well, never
dropped in favour of frames. Everything here runs on the event loop.
"""

from __future__ import annotations

import asyncio
from collections import deque
from dataclasses import dataclass
from typing import Any

from service.wire import PublishedFrame


@dataclass
class SubscriberStats:
    sent: int = 0
    dropped: int = 0  # queue full: older frame discarded
    rate_skipped: int = 0  # thinned out by max_rate


class Subscriber:
    def __init__(self, hub: Hub, capacity: int) -> None:
        self._hub = hub
        self._frames: deque[PublishedFrame] = deque()
        self._events: deque[dict[str, Any]] = deque(maxlen=64)
        self.capacity = capacity
        self.stats = SubscriberStats()
        self.max_queued = 0
        self._wake = asyncio.Event()
        self.closed = False

    def offer(self, frame: PublishedFrame) -> None:
        if len(self._frames) >= self.capacity:
            self._frames.popleft()
            self.stats.dropped += 1
            self._hub.dropped += 1
        self._frames.append(frame)
        self.max_queued = max(self.max_queued, len(self._frames))
        self._wake.set()

    def notify(self, event: dict[str, Any]) -> None:
        self._events.append(event)
        self._wake.set()

    def close(self) -> None:
        self.closed = True
        self._wake.set()

    def describe(self) -> dict[str, int]:
        return {
            "sent": self.stats.sent,
            "dropped": self.stats.dropped,
            "rate_skipped": self.stats.rate_skipped,
            "queued": len(self._frames),
            "max_queued": self.max_queued,
            "capacity": self._hub.queue,
        }

    @property
    def queued(self) -> int:
        return len(self._frames)

    async def next(self) -> PublishedFrame | dict[str, Any] | None:
        """The next event or frame (events first); None once closed."""
        while True:
            if self._events:
                return self._events.popleft()
            if self._frames:
                frame = self._frames.popleft()
                if len(self._frames) <= self._hub.queue:
                    self.capacity = self._hub.queue  # a resume backlog has drained
                return frame
            if self.closed:
                return None
            self._wake.clear()
            await self._wake.wait()


class Hub:
    def __init__(self, *, queue: int = 8, resume_frames: int = 300) -> None:
        self.queue = queue
        self._buffer: deque[PublishedFrame] = deque(maxlen=max(resume_frames, 1))
        self._resume = resume_frames > 0
        self._subs: set[Subscriber] = set()
        self.published = 0
        self.dropped = 0
        self.last_seq: int | None = None
        self.finished: deque[dict[str, int]] = deque(maxlen=32)  # stats of gone subscribers

    @property
    def subscribers(self) -> int:
        return len(self._subs)

    def publish(self, frame: PublishedFrame) -> None:
        self.published += 1
        self.last_seq = frame.seq
        if self._resume:
            self._buffer.append(frame)
        for sub in self._subs:
            sub.offer(frame)

    def broadcast(self, event: dict[str, Any]) -> None:
        for sub in self._subs:
            sub.notify(event)

    def subscribe(self, from_seq: int | None = None) -> tuple[Subscriber, dict[str, Any]]:
        """A new subscriber, pre-filled from the resume buffer when `from_seq` is given.

        The resume report says which frames it will get: `from_seq`, `first_seq` (the first
        buffered one it receives) and `missed` (frames older than the buffer, now gone).
        """
        buffered = list(self._buffer) if self._resume else []
        sub = Subscriber(self, self.queue)
        report: dict[str, Any] = {"requested": from_seq, "first_seq": None, "missed": 0}
        if from_seq is not None:
            replay = [f for f in buffered if f.seq >= from_seq]
            if replay:
                report["first_seq"] = replay[0].seq
                report["missed"] = max(0, replay[0].seq - from_seq)
            elif self.last_seq is not None and from_seq <= self.last_seq:
                report["missed"] = self.last_seq - from_seq + 1
            sub.capacity = max(self.queue, len(replay))  # the whole resume backlog fits once
            for f in replay:
                sub.offer(f)
        self._subs.add(sub)
        return sub, report

    def unsubscribe(self, sub: Subscriber) -> None:
        if sub in self._subs:
            self._subs.discard(sub)
            self.finished.append(sub.describe())
        sub.close()

    @property
    def rate_skipped(self) -> int:
        """Frames thinned out by `max_rate`, over current and finished subscribers."""
        live = sum(s.stats.rate_skipped for s in self._subs)
        return live + sum(s.get("rate_skipped", 0) for s in self.finished)

    def describe_subscribers(self) -> list[dict[str, int]]:
        return [s.describe() for s in self._subs]

    def close(self) -> None:
        for sub in list(self._subs):
            sub.close()
        self._subs.clear()
