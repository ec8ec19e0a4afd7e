"""Silence C++ output of GTSAM during the window solves.

GTSAM's GeneralSFMFactor2 writes one line to C++ std::cout ("CheiralityException: Landmark l.. behind Camera x..")
for every landmark behind a camera at every error evaluation. The factor then counts that residual as zero, which is
the behaviour the solve relies on, so the line tells a user nothing they can act on. One 60-frame synthetic replay
printed 1559 of them. File descriptor 1 goes to /dev/null while a solve runs. That is process-wide: nothing else
writes to stdout then (the replay prints between rounds, on the thread that solves; the node logs to stderr), and a
reference count lets two solves overlap.
"""
from __future__ import annotations

import functools
import os
import sys
import threading
from contextlib import contextmanager
from typing import Callable, Iterator, TypeVar

_lock = threading.Lock()
_depth = 0
_saved: int | None = None
F = TypeVar("F", bound=Callable)


@contextmanager
def cpp_stdout_silenced() -> Iterator[None]:
    global _depth, _saved
    with _lock:
        if _depth == 0:
            sys.stdout.flush()               # what Python printed before goes out first
            null = os.open(os.devnull, os.O_WRONLY)
            _saved = os.dup(1)
            os.dup2(null, 1)
            os.close(null)
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _saved is not None:
                os.dup2(_saved, 1)
                os.close(_saved)
                _saved = None


def silenced(fn: F) -> F:
    """Decorator: `fn` runs with C++ stdout silenced."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with cpp_stdout_silenced():
            return fn(*args, **kwargs)
    return wrapper  # type: ignore[return-value]
