"""The hang watchdog (poetjax/run/watchdog.py): its decision on sampled clocks, its thread, and a
generation loop whose step hangs ending with the resumable status 75 (a run in memory: never)."""

import os
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from poetjax.run import watchdog


def _samples(walls, cpus):
    return list(zip(walls, cpus))


def test_hung_needs_a_whole_idle_window():
    walls = [float(t) for t in range(0, 31, 1)]  # 30 s sampled every second
    idle = _samples(walls, [5.0] * len(walls))
    assert watchdog.hung(idle, window_s=30.0, interval_s=1.0)
    assert not watchdog.hung(idle[:-1], window_s=30.0, interval_s=1.0)  # 29 s: not yet
    busy = _samples(walls, [0.5 * t for t in walls])  # half a core
    assert not watchdog.hung(busy, window_s=30.0, interval_s=1.0)
    # 1 % of a core is the line: just above it is not a hang, just below it is
    assert not watchdog.hung(_samples(walls, [0.011 * t for t in walls]), 30.0, 1.0)
    assert watchdog.hung(_samples(walls, [0.009 * t for t in walls]), 30.0, 1.0)


def test_hung_judges_the_last_window_alone():
    """A step that compiled (busy) for a minute and then stopped advancing is a hang one window
    after it stopped, whatever it used before."""
    walls = [float(t) for t in range(0, 91)]
    cpus = [min(t, 60.0) for t in walls]  # one core until 60 s, nothing after
    assert watchdog.hung(_samples(walls, cpus), window_s=30.0, interval_s=1.0)
    assert not watchdog.hung(_samples(walls[:89], cpus[:89]), window_s=30.0, interval_s=1.0)


def test_a_stopped_process_is_not_hung():
    """SIGSTOP stops the sampling thread too: the sample after it comes late, and the idle time
    before that gap does not count."""
    walls = [float(t) for t in range(0, 20)] + [620.0 + t for t in range(0, 20)]
    cpus = [3.0] * len(walls)
    assert not watchdog.hung(_samples(walls, cpus), window_s=30.0, interval_s=1.0)
    walls2 = walls + [640.0 + t for t in range(0, 11)]
    assert watchdog.hung(_samples(walls2, [3.0] * len(walls2)), window_s=30.0, interval_s=1.0)


def test_window_from_env(monkeypatch):
    monkeypatch.delenv(watchdog.ENV, raising=False)
    assert watchdog.window_from_env() == watchdog.DEFAULT_WINDOW_S
    monkeypatch.setenv(watchdog.ENV, "0")
    assert watchdog.window_from_env() == 0.0
    monkeypatch.setenv(watchdog.ENV, "90")
    assert watchdog.window_from_env() == 90.0
    for bad in ("-1", "ten", "inf", "nan"):
        monkeypatch.setenv(watchdog.ENV, bad)
        with pytest.raises(SystemExit, match=r"\$POETJAX_WATCHDOG_S = '.*' is invalid: must be"):
            watchdog.window_from_env()


def test_the_thread_fires_on_an_idle_step_and_not_on_a_busy_one():
    fired = threading.Event()
    dog = watchdog.Watchdog(0.4, interval_s=0.02, on_hang=fired.set)
    with dog.armed():  # busy for 1 s: one core
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            pass
    assert not fired.is_set()
    with dog.armed():  # idle: the sleep uses no CPU
        assert fired.wait(timeout=5.0)
    assert dog.fired
    off = watchdog.Watchdog(0.0, on_hang=fired.set)
    with off.armed():
        time.sleep(0.05)
    assert off._thread is None  # a window of 0: no thread at all


def test_disarmed_between_steps_does_not_count():
    """Idle time between two armed steps (the loop's own work, a paused foreground) is not a
    step's: each arming starts a fresh window."""
    fired = threading.Event()
    dog = watchdog.Watchdog(0.5, interval_s=0.02, on_hang=fired.set)
    for _ in range(3):
        with dog.armed():
            time.sleep(0.3)
        time.sleep(0.4)
    assert not fired.is_set()


_HANGING_LOOP = textwrap.dedent("""
    import time, types
    from pathlib import Path
    import numpy as np
    from poetjax.run import loop

    class Run:
        done, write, run_dir = False, False, Path("/nonexistent/run")
        def finish(self, s, why): self.done = True
        def record(self, s, m, dt):
            return {"generation": int(s.generation), "evaluations": 0, "active_pairs": 1,
                    "best_fitness": 0.0}
        def save(self, s): pass
        def close(self): pass

    mod = types.SimpleNamespace(name="static", evaluations=lambda s: 0, progress=lambda m: "")
    state = types.SimpleNamespace(generation=np.asarray(0))
    b = loop.Batch(mod=mod, runs=[Run()], views=lambda h: [h], pick=lambda m, i: m,
                   batched=False, files=True)
    def step(s):
        time.sleep(60)  # blocked, using no CPU, as a hung XLA call
        return types.SimpleNamespace(generation=np.asarray(int(s.generation) + 1)), {
            "best_fitness": 0.0}
    loop.loop(b, state, step, None, 3, {"checkpoint_every": 1})
""")


def test_a_hanging_generation_ends_the_process_with_status_75():
    env = dict(os.environ, **{watchdog.ENV: "1"})
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-c", _HANGING_LOOP], env=env, capture_output=True,
                       text=True, timeout=50)
    assert p.returncode == watchdog.HUNG_EXIT, (p.returncode, p.stderr[-2000:])
    assert time.monotonic() - t0 < 40  # well before the step's 60 s
    assert "[watchdog] the generation in flight used no CPU for 1 s: a hang" in p.stderr
    assert "resume with --resume /nonexistent/run" in p.stderr
    assert "in step" in p.stderr  # the main thread's stack, at the blocked call


def test_a_run_in_memory_has_no_watchdog():
    """Nothing to resume from: a notebook's in-memory run is never ended by the watchdog."""
    src = (_HANGING_LOOP.replace("files=True", "files=False").replace("time.sleep(60)",
                                                                        "time.sleep(2.5)")
           .replace("None, 3,", "None, 1,"))  # one generation idle for 2.5 windows
    env = dict(os.environ, **{watchdog.ENV: "1"})
    p = subprocess.run([sys.executable, "-c", src], env=env, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "[watchdog]" not in p.stderr
