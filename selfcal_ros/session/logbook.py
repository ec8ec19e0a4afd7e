"""The session's log: every line goes to a sink (the node's rclpy logger, or print) and the recent ones are kept
for tests and post-mortems; bad input is throttled so a broken stream neither floods the log nor grows memory."""
from __future__ import annotations

import re
import threading
import time
from collections import OrderedDict, deque
from typing import Callable

LOG_REPEAT_S = 60.0          # a repeated warning is logged again at most this often, with a count
KINDS_KEPT = 64              # throttled message kinds remembered (the oldest is forgotten first)

Sink = Callable[[str, str], None]   # (level: debug | info | warning | error, line)


class Logbook:
    def __init__(self, sink: Sink) -> None:
        self.sink = sink
        self.recent: deque[tuple[str, str]] = deque(maxlen=200)   # (level, line), debug lines excluded
        self.seen: OrderedDict[str, list] = OrderedDict()           # throttled kinds: key -> [last time, count]
        self._lock = threading.Lock()

    def __call__(self, level: str, text: str) -> None:
        if level != "debug":
            self.recent.append((level, text))
        self.sink(level, text)

    def throttled(self, level: str, text: str) -> None:
        """Logged once per kind (numbers ignored), then at most every LOG_REPEAT_S with a count."""
        key = re.sub(r"[-+]?\d[\d.e+-]*", "#", text)
        now = time.monotonic()
        with self._lock:
            seen = self.seen.get(key)
            if seen is not None and now - seen[0] < LOG_REPEAT_S:
                seen[1] += 1
                return
            repeats = seen[1] if seen else 0
            self.seen[key] = [now, 0]
            self.seen.move_to_end(key)
            while len(self.seen) > KINDS_KEPT:
                self.seen.popitem(last=False)
        self(level, text + (f" (and {repeats} similar since)" if repeats else ""))
