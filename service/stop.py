"""A stop request that a signal handler may make at any moment (``StopFlag``)."""

from __future__ import annotations

import time


class StopFlag:
    """``threading.Event``'s ``set`` / ``is_set`` / ``wait`` for a stop request, but ``set`` takes
    no lock: a signal handler may call it at any moment.

    Python runs a signal handler in the main thread between two bytecodes, also while that
    thread holds a lock. ``threading.Event.set`` takes the event's lock, and so a handler that
    calls it can wait forever for a lock its own thread holds: when the handler runs inside
    ``Event.wait`` just after the timed wait took the lock back (the signal went to another
    thread, and the main thread noticed it only then), or inside an earlier handler's
    ``Event.set`` (two signals at once: ``timeout`` forwards the SIGINT it gets to its command).
    Seen here: ``timeout 150 imu-aligner serve`` ignored every later SIGINT, its main thread
    blocked in nested handlers, each in ``Condition.__enter__``. ``wait`` polls instead, every
    ``POLL_S`` at most.
    """

    POLL_S = 0.05
    __slots__ = ("_set",)

    def __init__(self) -> None:
        self._set = False

    def set(self) -> None:
        self._set = True

    def is_set(self) -> bool:
        return self._set

    def wait(self, timeout: float | None = None) -> bool:
        """True once set; False when ``timeout`` (s) passed first."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._set:
            if deadline is None:
                time.sleep(self.POLL_S)
                continue
            left = deadline - time.monotonic()
            if left <= 0.0:
                return False
            time.sleep(min(self.POLL_S, left))
        return True
