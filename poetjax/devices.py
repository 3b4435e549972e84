"""Every core as an XLA device, and evaluations split over devices.

On a CPU one XLA device runs a vmapped batch mostly on one thread; XLA's forced host devices
(``--xla_force_host_platform_device_count``) give each core a device of its own, and an evaluation
whose walkers are split over them runs the shares in parallel (≈ 2x on 2 cores, see
docs/design.md "All cores"). ``use_all_cores`` must run before jax starts its backend (the first
array or device query); the programs call it after parsing ``--devices``.

``split_rows(fn, n)`` maps a function over the leading (walker) axis of its arguments on ``n``
devices with ``shard_map``: rows are padded to a multiple of ``n`` by repeating row 0 and the padding
is cut from the result, so any row count works (ES's 2K + 1, odd populations). Every device runs its
own share to completion (its own while-loop), so a share whose episodes end early stops early.
"""

from __future__ import annotations

import functools
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

FLAG = "--xla_force_host_platform_device_count"
# A device whose share of an evaluation ends early waits for the others at the program's next
# collective; XLA:CPU warns after 20 s and aborts the process (a check failure) a little later. On a
# loaded machine or with a large share that wait is legitimate, so it gets a day (see design.md).
COLLECTIVE_FLAGS = {"--xla_cpu_collective_call_warn_stuck_timeout_seconds": 600,
                    "--xla_cpu_collective_call_terminate_timeout_seconds": 86400}
AXIS = "walkers"
ENV = "POETJAX_DEVICES"  # overrides the default device count of the programs (e.g. tests: 1)


def cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def forced_host_devices() -> int | None:
    """The host device count XLA_FLAGS asks for, or None when it does not set one."""
    m = re.search(FLAG + r"=(\d+)", os.environ.get("XLA_FLAGS", ""))
    return int(m.group(1)) if m else None


def _started() -> bool:
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def use_all_cores(n: int | None = None, processes: bool = False) -> int:
    """Ask XLA for ``n`` host devices (default: ``$POETJAX_DEVICES``, else one per core) before jax
    starts; returns the host device count in force. A count already in XLA_FLAGS is kept (the
    user's choice), and so is everything once jax has started (a warning-free no-op then: the
    count in force is returned). Only the CPU platform reads the flag; accelerators are unaffected.
    With more than one device, or ``processes`` (a multi-process run), it also lengthens XLA:CPU's
    collective timeouts (``COLLECTIVE_FLAGS``, each unless XLA_FLAGS sets it): an uneven split
    would otherwise abort a run whose shares finish > 40 s apart.

    In a notebook: ``import poetjax.devices; poetjax.devices.use_all_cores()`` as the first cell.
    """
    if n is not None and (not isinstance(n, int) or isinstance(n, bool) or n < 1):
        raise ValueError(f"devices = {n!r} is invalid: must be an int >= 1")
    have = forced_host_devices()
    if _started():
        return len(jax.devices("cpu")) if have is None else have
    flags = os.environ.get("XLA_FLAGS", "")
    add = []
    if have is None:
        if n is None:
            env = os.environ.get(ENV)
            n = _env_count(env) if env else cores()
        add.append(f"{FLAG}={n}")
    count = n if have is None else have
    if processes or count > 1:  # collectives run between devices; on one device the flags stay
        # unset, since jax's cache key hashes XLA_FLAGS (the device count excepted): a one-device
        # program has one key whether or not this ran first (a notebook, a test)
        add += [f"{k}={v}" for k, v in COLLECTIVE_FLAGS.items() if k not in flags]
    os.environ["XLA_FLAGS"] = " ".join([flags, *add]).strip()
    return count


def _env_count(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise ValueError(f"${ENV} = {text!r} is invalid: must be an int >= 1")
    return int(text)


def available() -> int:
    """Devices of the default backend (all processes)."""
    return jax.device_count()


@functools.lru_cache(maxsize=None)
def mesh(n: int) -> Mesh:
    """A 1-D mesh over the first ``n`` devices of the default backend."""
    devs = jax.devices()
    if n > len(devs):
        raise ValueError(f"devices = {n} is invalid: this process sees {len(devs)} "
                         f"{jax.default_backend()} device(s)")
    return Mesh(np.asarray(devs[:n]), (AXIS,))


def pad_rows(x: jax.Array, multiple: int) -> jax.Array:
    """x with its leading axis padded to a multiple of ``multiple`` by repeating row 0."""
    pad = (-x.shape[0]) % multiple
    if not pad:
        return x
    return jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])])


def split_rows(fn, n: int, num_rowed: int):
    """``fn(*rowed, *shared)`` with its first ``num_rowed`` arguments' leading axis split over ``n``
    devices (padded, cut back after); the other arguments are replicated. Every output leaf must
    have the rows as its leading axis. ``n == 1`` returns ``fn`` itself (the one-device program)."""
    if n == 1:
        return fn

    def split(*args):
        rowed, shared = args[:num_rowed], args[num_rowed:]
        rows = jax.tree.leaves(rowed)[0].shape[0]
        padded = jax.tree.map(lambda x: pad_rows(x, n), rowed)
        specs = (jax.tree.map(lambda _: PartitionSpec(AXIS), padded),
                 jax.tree.map(lambda _: PartitionSpec(), shared))
        out = jax.shard_map(lambda r, s: fn(*r, *s), mesh=mesh(n), in_specs=specs,
                            out_specs=PartitionSpec(AXIS), check_vma=False)(padded, shared)
        return jax.tree.map(lambda x: x[:rows], out)

    return split
