"""``poetjax.programs.Program``: a generation program is traced once per machine and compiled
once per process, and a stored program gives the traced one's bits."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from poetjax import programs


def _step(state):
    x, n = state["x"], state["n"]
    return {"x": jnp.sin(x) * 1.5 + jnp.cumsum(x), "n": n + 1}


def _fresh():
    return {"x": jnp.linspace(0.0, 1.0, 16, dtype=jnp.float32), "n": jnp.int32(0)}


def test_a_program_compiles_once_from_a_fresh_state_and_from_its_own_outputs(tmp_path):
    """The first call gets a fresh (uncommitted) state, the later ones the committed outputs of
    the last: both must lower to the one program (they once did not, and every run compiled its
    generation program twice on one device)."""
    prog = programs.Program(_step, "test|once", directory=tmp_path)
    state = _fresh()
    for _ in range(3):
        state = prog(state)
    assert prog.status == "traced"
    assert prog._call._cache_size() == 1
    assert int(state["n"]) == 3


def test_a_stored_program_is_loaded_and_gives_the_traced_bits(tmp_path):
    traced = programs.Program(_step, "test|stored", directory=tmp_path)
    a = traced(traced(_fresh()))
    loaded = programs.Program(_step, "test|stored", directory=tmp_path)  # a later start
    b = loaded(loaded(_fresh()))
    assert (traced.status, loaded.status) == ("traced", "loaded")
    assert loaded._call._cache_size() == 1
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    plain = jax.jit(_step)(jax.jit(_step)(_fresh()))
    np.testing.assert_array_equal(np.asarray(a["x"]), np.asarray(plain["x"]))
