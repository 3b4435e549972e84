"""A watchdog for a generation that hangs: a step in flight that uses no CPU for minutes.

XLA:CPU once stopped advancing inside a generation with the load average at 0, and the long
collective timeouts that let a slow device share finish (docs/design.md, "Collective timeouts")
turn such a hang into a silent wait that can eat a whole unattended session. ``Watchdog`` samples
the process's CPU time (every thread's) while a step runs; when the process has used less than
``min_cpu`` of one core over ``window_s`` seconds of uninterrupted wall time, it prints every
thread's stack and ends the process with ``HUNG_EXIT`` (75). Nothing is lost: the run resumes from
its last checkpoint with ``--resume``, as after any kill. A stopped process (SIGSTOP, a suspended
machine) is not a hang: a sample more than ``GAP_INTERVALS`` intervals after the one before starts
the window again. ``$POETJAX_WATCHDOG_S`` sets the window (default 600 s; 0 turns it off). On an
accelerator the host waits for the device without using CPU, so only CPU runs have one.
"""

from __future__ import annotations

import contextlib
import faulthandler
import math
import os
import sys
import threading
import time
from typing import Callable

from poetjax.run.validate import invalid

ENV = "POETJAX_WATCHDOG_S"
DEFAULT_WINDOW_S = 600.0
HUNG_EXIT = 75  # EX_TEMPFAIL: try again (resume)
MIN_CPU = 0.01  # of one core: a hang leaves the process idle, a loaded machine still gives it more
SAMPLES_PER_WINDOW = 20
GAP_INTERVALS = 3.0


def window_from_env() -> float:
    """The window in seconds from ``$POETJAX_WATCHDOG_S`` (0: off); refuses what is not >= 0."""
    raw = os.environ.get(ENV, "").strip()
    if not raw:
        return DEFAULT_WINDOW_S
    try:
        w = float(raw)
    except ValueError:
        w = float("nan")
    if not w >= 0.0 or w == float("inf"):
        raise invalid(f"${ENV}", raw, "seconds, a finite number >= 0 (0: no watchdog)")
    return w


def hung(samples, window_s: float, interval_s: float, min_cpu: float = MIN_CPU) -> bool:
    """Whether ``samples`` [(wall s, cpu s)], oldest first, end in at least ``window_s`` of
    uninterrupted sampling (no gap above ``GAP_INTERVALS * interval_s``) during which the process
    used less than ``min_cpu`` × wall seconds of CPU."""
    if len(samples) < 2:
        return False
    wall1, cpu1 = samples[-1]
    start = len(samples) - 1
    while start > 0 and samples[start][0] - samples[start - 1][0] <= GAP_INTERVALS * interval_s:
        start -= 1
    inside = [s for s in samples[start:] if wall1 - s[0] >= window_s]
    if not inside:
        return False
    wall0, cpu0 = inside[-1]  # the latest sample a whole window back: the last window alone
    return (cpu1 - cpu0) < min_cpu * (wall1 - wall0)


class Watchdog:
    """Arm it around a step (``with dog.armed(): ...``); while armed, a daemon thread samples
    ``cpu()`` and ``clock()`` every ``interval_s`` and calls ``on_hang()`` once when ``hung``.
    ``window_s`` 0 makes it do nothing. ``on_hang`` defaults to ``exit_hung(what)``."""

    def __init__(self, window_s: float, what: str = "", interval_s: float | None = None,
                 min_cpu: float = MIN_CPU, on_hang: Callable[[], None] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 cpu: Callable[[], float] = time.process_time):
        self.window_s, self.min_cpu, self.clock, self.cpu = float(window_s), min_cpu, clock, cpu
        self.interval_s = (interval_s if interval_s is not None
                           else max(self.window_s / SAMPLES_PER_WINDOW, 1e-3))
        self.on_hang = on_hang if on_hang is not None else (lambda: exit_hung(what, self.window_s))
        self._samples: list = []
        self._keep = int(math.ceil(2 * self.window_s / self.interval_s)) + 2  # two windows
        self._armed = threading.Event()
        self._lock = threading.Lock()
        self._thread = None
        self.fired = False

    @contextlib.contextmanager
    def armed(self):
        self.arm()
        try:
            yield self
        finally:
            self.disarm()

    def arm(self) -> None:
        if self.window_s <= 0:
            return
        with self._lock:
            self._samples = [(self.clock(), self.cpu())]
        self._armed.set()
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="poetjax-watchdog", daemon=True)
            self._thread.start()

    def disarm(self) -> None:
        self._armed.clear()
        with self._lock:
            self._samples = []

    def _run(self) -> None:
        while True:
            self._armed.wait()
            time.sleep(self.interval_s)
            with self._lock:
                if not self._armed.is_set():
                    continue
                self._samples.append((self.clock(), self.cpu()))
                del self._samples[:-self._keep]
                fire = not self.fired and hung(self._samples, self.window_s, self.interval_s,
                                               self.min_cpu)
                if fire:
                    self.fired = True
            if fire:
                self.on_hang()


def exit_hung(what: str, window_s: float) -> None:
    """Say that the step hung, print every thread's stack and end the process (``HUNG_EXIT``): the
    main thread is blocked inside XLA, so nothing can be raised there."""
    print(f"\n[watchdog] the generation in flight used no CPU for {window_s:.0f} s: a hang. "
          f"Every thread's stack follows; exiting with status {HUNG_EXIT}. "
          f"{what}".rstrip(), file=sys.stderr, flush=True)
    faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    sys.stdout.flush()
    os._exit(HUNG_EXIT)
