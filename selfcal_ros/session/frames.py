"""The bounded frame queue between the image callback (executor) and the ingest thread."""
from __future__ import annotations

import threading
from collections import deque
from typing import Any


class FrameQueue:
    """Bounded FIFO of decoded frames between the image callback and the ingest thread; when full the *oldest*
    frame is dropped (the newest motion matters most) and counted. `wait_idle` lets the worker give way to the
    ingest: the solver holds the GIL inside each call into GTSAM, and an image thread that waits there each time
    it releases the GIL (cv2, torch) fell behind a 10 Hz stream (measured: ingest p90 185 ms, 17.8 ms with it)."""

    def __init__(self, size: int) -> None:
        self.items: deque = deque()
        self.size = size
        self.dropped = 0
        self.peak = 0                  # high-water mark: the bench and diagnostics show the bound holds
        self.busy = False              # an item was taken and is being ingested
        self.cond = threading.Condition()

    def __len__(self) -> int:
        return len(self.items)

    def put(self, item: Any) -> None:
        with self.cond:
            while len(self.items) >= self.size:
                self.items.popleft()
                self.dropped += 1
            self.items.append(item)
            self.peak = max(self.peak, len(self.items))
            self.cond.notify_all()

    def get(self, timeout: float) -> Any | None:
        with self.cond:
            if not self.items:
                self.cond.wait(timeout)
            self.busy = bool(self.items)
            return self.items.popleft() if self.items else None

    def done(self) -> None:
        """The item from get() is ingested."""
        with self.cond:
            self.busy = False
            self.cond.notify_all()

    def wait_idle(self, timeout: float) -> bool:
        """Block until no frame waits or is being ingested (at most `timeout` s) -> whether it is idle."""
        with self.cond:
            return self.cond.wait_for(lambda: not self.items and not self.busy, timeout)
