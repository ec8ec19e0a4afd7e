"""The supervisor of a session's threads (ingest, worker): a thread that dies is restarted with a backoff, its fault
stays on /diagnostics until the restarted thread works again, and the watchdog's own lateness measures how blocked
the caller (the node's executor) is.

Test hook: SELFCAL_FAILPOINTS="worker_round:N,ingest:N" makes the next N worker rounds / ingested frames raise
(N = * for always), to exercise the fault path in a live process.
"""
from __future__ import annotations

import threading
import time
import traceback
from collections import deque
from typing import Callable

from selfcal_ros.session.logbook import Logbook

WATCHDOG_PERIOD_S = 0.5
BACKOFF_MAX_S = 30.0


def parse_failpoints(text: str) -> dict[str, int]:
    """"worker_round:2,ingest:*" -> {"worker_round": 2, "ingest": -1} (-1: always)."""
    out: dict[str, int] = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        name, _, n = item.partition(":")
        out[name] = -1 if n in ("*", "") else int(n) if n.isdigit() else 0
    return out


class Supervisor:
    """loops: thread name -> its body (returns when `stopping` is set). `watchdog()` is called every
    WATCHDOG_PERIOD_S by the owner (the node's timer)."""

    def __init__(self, loops: dict[str, Callable[[], None]], log: Logbook, failpoints: str = "") -> None:
        self.loops = loops
        self.log = log
        self.stopping = threading.Event()
        self.threads: dict[str, threading.Thread] = {}
        self.faults: dict[str, str] = {}     # thread -> its last fault, until it works again
        self.restarts = {t: 0 for t in loops}
        self.lags: deque[float] = deque(maxlen=2000)   # watchdog lateness: is its caller blocked?
        self._consecutive = {t: 0 for t in loops}
        self._died: dict[str, float] = {}
        self._failpoints = parse_failpoints(failpoints)
        self._last_tick: float | None = None
        self._lock = threading.Lock()

    def start(self) -> None:
        for name in self.loops:
            self._spawn(name)

    def stop(self, timeout: float = 30.0) -> None:
        self.stopping.set()
        for t in list(self.threads.values()):
            t.join(timeout=timeout)

    def failpoint(self, name: str) -> None:
        n = self._failpoints.get(name, 0)
        if n:
            self._failpoints[name] = n - 1 if n > 0 else n
            raise RuntimeError(f"failpoint {name}")

    def recovered(self, name: str) -> None:
        """`name` did a unit of work: its fault is over."""
        if self._consecutive[name] or name in self.faults:
            with self._lock:
                self._consecutive[name] = 0
                self.faults.pop(name, None)

    def fault_lines(self) -> list[str]:
        with self._lock:
            return list(self.faults.values())

    def _spawn(self, name: str) -> None:
        t = threading.Thread(target=self._main, args=(name,), name=f"selfcal-{name}", daemon=True)
        self.threads[name] = t
        t.start()

    def _main(self, name: str) -> None:
        try:
            self.loops[name]()
        except Exception as e:  # noqa: BLE001 - any fault: the watchdog restarts this thread
            text = f"{name} thread failed: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            with self._lock:
                self.faults[name] = text
                self._died[name] = time.monotonic()
                self._consecutive[name] += 1
            self.log("error", f"{text}; the last good calibration stays published, restarting the thread")
            self.log("debug", "".join(traceback.format_exception(e)))   # for developers, not the operator

    def watchdog(self) -> None:
        """Measures its own lateness (a blocked executor shows here) and restarts dead threads."""
        now = time.monotonic()
        if self._last_tick is not None:
            self.lags.append(max(0.0, now - self._last_tick - WATCHDOG_PERIOD_S))
        self._last_tick = now
        if self.stopping.is_set():
            return
        for name, t in list(self.threads.items()):
            if t.is_alive():
                continue
            with self._lock:
                if name not in self._died:  # died without an Exception (SystemExit, ...): still a fault
                    self.faults[name] = f"{name} thread exited unexpectedly"
                    self._died[name], self._consecutive[name] = now, self._consecutive[name] + 1
                backoff = min(BACKOFF_MAX_S, WATCHDOG_PERIOD_S * 2 ** (self._consecutive[name] - 1))
                if now - self._died[name] < backoff:
                    continue
                del self._died[name]
                self.restarts[name] += 1
            self.log("warning", f"{name} thread restarted (restart {self.restarts[name]})")
            self._spawn(name)
