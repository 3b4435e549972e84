"""Devices and processes of a run: the device count (before jax starts), ``jax.distributed``,
process 0's decisions shared with every process, and the state's layout over devices.

With several processes, process 0 alone reads and writes the run directory; ``share`` gives its
plan (or its refusal) to every process, ``broadcast_state`` its restored state, ``to_host`` gathers
a sharded tree back to numpy on every process.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import numpy as np

from poetjax import devices, runfiles
from poetjax.checks import is_int
from poetjax.run.validate import invalid


def multi() -> bool:
    return jax.process_count() > 1


def joining(args) -> bool:
    """Whether ``join`` will start a multi-process run (any of its flags given)."""
    return bool(args.distributed) or any(
        v is not None for v in (args.coordinator, args.num_processes, args.process_id))


def join(args) -> None:
    """``jax.distributed.initialize`` when any of ``--coordinator/--num-processes/--process-id/
    --distributed`` is given (``--distributed`` alone: SLURM / Open MPI autodetection)."""
    if not joining(args):
        return
    explicit = (args.coordinator, args.num_processes, args.process_id)
    if args.num_processes is not None and args.num_processes < 1:
        raise invalid("--num-processes", args.num_processes, "an int >= 1")
    if args.process_id is not None and args.num_processes is not None and not (
            0 <= args.process_id < args.num_processes):
        raise invalid("--process-id", args.process_id,
                      f"an int in [0, {args.num_processes - 1}] (--num-processes - 1)")
    if any(v is not None for v in explicit) and any(v is None for v in explicit):
        missing = [f for f, v in zip(("--coordinator", "--num-processes", "--process-id"), explicit)
                   if v is None]
        raise SystemExit(f"{', '.join(missing)} missing: give --coordinator HOST:PORT, "
                         f"--num-processes N and --process-id I together, or --distributed alone "
                         f"to autodetect them (SLURM / Open MPI)")
    from poetjax import distributed

    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except (RuntimeError, ValueError) as e:
        raise SystemExit(f"cannot join the distributed run: {e}") from None


def _recorded_devices(args) -> int | None:
    """The device count the ``--resume`` run was made with (options.devices of its config.json, of
    a batch's first run; 1 when not recorded), or None for a new run or an unreadable directory
    (``resume.plan`` then reports what is wrong). ``runfiles`` imports no jax: jax must not start
    before the devices are configured."""
    if args.resume is None:
        return None
    top = Path(args.resume)
    try:
        if (top / runfiles.SEEDS_FILE).is_file():
            top = top / json.loads((top / runfiles.SEEDS_FILE).read_text())["runs"][0]
        n = runfiles.read_config(top).get("options", {}).get("devices", 1)
    except (OSError, ValueError, KeyError, IndexError, TypeError, AttributeError,
            runfiles.CheckpointError):
        return None
    return n if is_int(n) and n >= 1 else None


def configure_devices(args) -> int | None:
    """Before jax starts: one host device per core unless told otherwise (``--devices``, the
    resumed run's recorded count, ``$POETJAX_DEVICES`` or the user's XLA_FLAGS). A resume under
    another count than recorded is refused unless ``--allow-device-change``. Returns the count
    asked for (None: every device)."""
    recorded = _recorded_devices(args)
    if (recorded is not None and args.devices is not None and args.devices != recorded
            and not args.allow_device_change):
        raise SystemExit(
            f"--devices = {args.devices} differs from the {recorded} device(s) {args.resume} was "
            f"run with: a run is a pure function of its config, seed and device count (the split "
            f"evaluation's float32 round-off depends on it); resume with --devices {recorded}, or "
            f"pass --allow-device-change to continue on {args.devices} device(s) anyway")
    want = args.devices if args.devices is not None else recorded
    devices.use_all_cores(want, processes=joining(args))
    return want


def devices_in_force(want: int | None) -> int:
    """Devices the evaluations are split over, once jax has started: every device of the run with
    several processes, else ``want`` (checked against what this process sees) or every device."""
    have = jax.device_count()
    if multi() or want is None:
        return have
    if want > have:
        raise SystemExit(f"--devices = {want} is invalid: this process sees {have} "
                         f"{jax.default_backend()} device(s) (on a CPU, XLA_FLAGS="
                         f"{os.environ.get('XLA_FLAGS', '')!r} fixes the host device count)")
    return want


def share(payload_fn):
    """Run ``payload_fn`` (returning a JSON-friendly object) on process 0 and give its result, or
    its SystemExit, to every process. Single-process: just calls it."""
    if not multi():
        return payload_fn()
    from jax.experimental import multihost_utils as mu

    if jax.process_index() == 0:
        try:
            msg = {"ok": payload_fn()}
        except SystemExit as e:
            msg = {"exit": str(e.code)}
        data = np.frombuffer(json.dumps(msg).encode(), np.uint8)
    else:
        data = np.zeros(0, np.uint8)
    n = int(mu.broadcast_one_to_all(np.asarray([data.size], np.int32))[0])
    buf = np.zeros(n, np.uint8)
    buf[:data.size] = data
    msg = json.loads(bytes(np.asarray(mu.broadcast_one_to_all(buf), np.uint8)).decode())
    if "exit" in msg:
        raise SystemExit(msg["exit"] if jax.process_index() == 0
                         else f"process 0 stopped the run: {msg['exit']}")
    return msg["ok"]


def place(state, method, cfg, shard: bool, batched: bool):
    """Lay ``state`` (host values, identical on every process) out for the step: individuals over
    every device (``shard``, and always with several processes), else as it is."""
    if not (shard or multi()):
        return state
    from poetjax import distributed, sharding

    try:
        shardings = sharding.state_shardings(state, sharding.make_mesh(), cfg.ga.pop_size, method,
                                             batched=batched)
    except ValueError as e:
        raise SystemExit(f"--shard: {e}") from None
    return distributed.place(state, shardings)


def to_host(tree):
    """``tree`` with every leaf readable here (numpy): a collective gather with several processes."""
    if not multi():
        return tree
    from poetjax import distributed

    return distributed.gather(tree)


def broadcast_state(state):
    """Process 0's state (restored or initial) on every process (host numpy)."""
    if not multi():
        return state
    from jax.experimental import multihost_utils as mu

    return jax.tree.map(np.asarray, mu.broadcast_one_to_all(state))
