"""A head start for compiles: jobs run one after another on a helper thread.

XLA compiles a program on about one core. While the main thread compiles or runs, a helper's
compiles fill another core (a cold ``make sweep`` compiled 9 programs, 31 s in all, one after
another; benchmarks/RESULTS.md, sessions 13 and 36). A job is only ever a head start: a
program the main thread needs before the helper has reached it is compiled there, and
:mod:`ehss_jax._retarget` serves one compile to both. So a job that fails is dropped, and
nothing runs where the process may use a single core (the helper would only take time from
the main thread).
"""

from __future__ import annotations

import queue
import threading


class Ahead:
    """A helper thread that runs submitted jobs in order, until :meth:`close`.

    ``stop`` is set on close; a long job that takes it can end before its next compile.
    :meth:`close` lets the job in progress finish (so no compile outlives its caller) and
    drops those not started. Use as a context manager or call :meth:`close` in a ``finally``.
    """

    def __init__(self, name: str):
        from . import _platform  # looked up at call time: tests stand in for one core

        self.stop = threading.Event()
        self._jobs: queue.Queue = queue.Queue()
        self._thread = None
        if _platform.usable_cores() >= 2:
            self._thread = threading.Thread(target=self._work, name=name, daemon=True)
            self._thread.start()

    @property
    def active(self) -> bool:
        return self._thread is not None

    def submit(self, fn, *args) -> None:
        if self._thread is not None:
            self._jobs.put((fn, args))

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None or self.stop.is_set():
                return
            fn, args = job
            try:
                fn(*args)
            except Exception:  # only a head start: the main thread compiles whatever is missing
                pass

    def close(self) -> None:
        if self._thread is not None:
            self.stop.set()
            self._jobs.put(None)
            self._thread.join()
            self._thread = None

    def __enter__(self) -> Ahead:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
