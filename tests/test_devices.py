"""poetjax.devices: the XLA flags ``use_all_cores`` sets before jax starts (in a fresh process)."""

import json
import os
import subprocess
import sys

import pytest

from poetjax import devices

PROBE = ("import json, os, sys; from poetjax import devices; n = devices.use_all_cores({arg}); "
         "import jax; print(json.dumps([n, len(jax.devices()), os.environ['XLA_FLAGS']]))")


def _probe(arg="None", xla_flags=None):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", devices.ENV)}
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    out = subprocess.run([sys.executable, "-c", PROBE.format(arg=arg)], env=env, check=True,
                         capture_output=True, text=True, timeout=120).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_asked_count_and_long_collective_timeouts():
    n, seen, flags = _probe("3")
    assert (n, seen) == (3, 3)
    assert f"{devices.FLAG}=3" in flags
    for k, v in devices.COLLECTIVE_FLAGS.items():  # an uneven split must not abort after 40 s
        assert f"{k}={v}" in flags.split()


def test_one_device_leaves_the_cache_key_flags_alone():
    """jax's compilation-cache key hashes XLA_FLAGS except the device count: with one device no
    other flag is set, so a CLI's one-device program has the key of a process that never called
    ``use_all_cores`` (a notebook, a test worker) and loads what that one compiled."""
    n, seen, flags = _probe("1")
    assert (n, seen) == (1, 1)
    assert flags.split() == [f"{devices.FLAG}=1"]
    from jax._src import cache_key

    assert devices.FLAG in cache_key.xla_flags_to_exclude_from_cache_key


def test_user_flags_are_kept():
    mine = f"{devices.FLAG}=2 --xla_cpu_collective_call_terminate_timeout_seconds=77"
    n, seen, flags = _probe("5", mine)
    assert (n, seen) == (2, 2)  # the user's count wins over the argument
    assert "--xla_cpu_collective_call_terminate_timeout_seconds=77" in flags.split()
    assert "--xla_cpu_collective_call_terminate_timeout_seconds=86400" not in flags
    assert "--xla_cpu_collective_call_warn_stuck_timeout_seconds=600" in flags.split()


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_bad_count_is_refused(bad):
    with pytest.raises(ValueError, match="devices = .* must be an int >= 1"):
        devices.use_all_cores(bad)
