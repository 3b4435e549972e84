"""POET's environment archive (``poetjax.poet.archive``): pure new / insert / mark_removed /
mark_solved / to_json on a small archive (capacity 4), eagerly and under jit alike. No physics."""

import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import terrain
from poetjax.poet import archive as A
from poetjax.poet.slots import pad_env

C = 4
ROOT = terrain.flat()
ROUGH = terrain.make(roughness=2.0)
PITS = terrain.make(roughness=0.5, pit_gap=(0.1, 0.8))


def _insert(arch, env, parent=0, generation=3, score=12.5, do=True):
    return A.insert(arch, do, terrain.feature_vector(env), env, parent, generation, score)


def _row_env(arch, i):
    return jax.tree.map(lambda x: x[i], arch.env)


def test_new_holds_only_the_root():
    a = A.new(C, ROOT)
    assert a.capacity == C and int(a.count) == 1 and int(a.annecs) == 0
    assert a.mask.tolist() == [True, False, False, False]
    np.testing.assert_array_equal(a.features[0], terrain.feature_vector(ROOT))
    np.testing.assert_array_equal(a.features[1:], 0.0)
    assert a.parent.tolist() == [-1] * C and a.admitted.tolist() == [0, -1, -1, -1]
    assert a.removed.tolist() == a.solved.tolist() == [-1] * C
    assert np.all(np.isneginf(a.score))
    chex.assert_trees_all_equal(_row_env(a, 0), ROOT)
    for i in range(1, C):
        chex.assert_trees_all_equal(_row_env(a, i), pad_env())


def test_insert_appends_every_field_at_the_next_id():
    a = _insert(A.new(C, ROOT), ROUGH, parent=0, generation=3, score=12.5)
    b = _insert(a, PITS, parent=1, generation=7, score=-4.0)
    assert int(b.count) == 3 and b.mask.tolist() == [True, True, True, False]
    assert b.parent.tolist() == [-1, 0, 1, -1] and b.admitted.tolist() == [0, 3, 7, -1]
    assert b.score.tolist()[1:3] == [12.5, -4.0] and b.removed.tolist() == [-1] * C
    np.testing.assert_array_equal(b.features[2], terrain.feature_vector(PITS))
    chex.assert_trees_all_equal(_row_env(b, 1), ROUGH)
    chex.assert_trees_all_equal(_row_env(b, 2), PITS)
    chex.assert_trees_all_equal(_row_env(b, 3), pad_env())
    # pure: the archive it was given is unchanged
    chex.assert_trees_all_equal(a, _insert(A.new(C, ROOT), ROUGH, parent=0, generation=3,
                                           score=12.5))


def test_insert_is_a_no_op_when_not_asked_or_full():
    a = _insert(A.new(C, ROOT), ROUGH)
    chex.assert_trees_all_equal(_insert(a, PITS, do=False), a)
    full = _insert(_insert(a, PITS), terrain.make(roughness=3.0))
    assert int(full.count) == C and not bool(A.has_room(full)) and bool(A.has_room(a))
    chex.assert_trees_all_equal(_insert(full, terrain.make(roughness=4.0)), full)


def test_mark_removed_sets_only_the_given_id():
    a = _insert(_insert(A.new(C, ROOT), ROUGH), PITS)
    r = A.mark_removed(a, 1, True, 40)
    assert r.removed.tolist() == [-1, 40, -1, -1]
    chex.assert_trees_all_equal(A.mark_removed(a, 1, False, 40), a)
    chex.assert_trees_all_equal(A.mark_removed(a, -1, False, 40), a)  # a padding slot's id


def test_mark_solved_once_never_the_root_nor_padding():
    a = _insert(_insert(A.new(C, ROOT), ROUGH), PITS)
    ids = jnp.array([0, 1, 2, -1], jnp.int32)  # slot 3 is padding
    s = A.mark_solved(a, ids, jnp.array([True, True, False, True]), 5)
    assert s.solved.tolist() == [-1, 5, -1, -1] and int(s.annecs) == 1
    s = A.mark_solved(s, ids, jnp.array([True, True, True, True]), 9)  # env 1 keeps generation 5
    assert s.solved.tolist() == [-1, 5, 9, -1] and int(s.annecs) == 2
    s = A.mark_solved(A.mark_removed(s, 1, True, 12), ids, jnp.zeros((4,), bool), 13)
    assert int(s.annecs) == 2  # never decreases, also after a removal


def test_updates_jit_to_the_same_archive():
    a = A.new(C, ROOT)
    args = (jnp.bool_(True), terrain.feature_vector(ROUGH), ROUGH, jnp.int32(0), jnp.int32(3),
            jnp.float32(12.5))
    chex.assert_trees_all_equal(jax.jit(A.insert)(a, *args), A.insert(a, *args))
    chex.assert_trees_all_equal(jax.jit(A.new, static_argnums=0)(C, ROOT), a)
    ids, solved = jnp.array([0, 1, -1, -1], jnp.int32), jnp.array([True, True, False, False])
    b = A.insert(a, *args)
    chex.assert_trees_all_equal(jax.jit(A.mark_solved)(b, ids, solved, jnp.int32(4)),
                                A.mark_solved(b, ids, solved, 4))


def test_to_json_lists_the_admitted_environments():
    a = _insert(_insert(A.new(C, ROOT), ROUGH, score=12.5), PITS, parent=1, generation=7,
                score=float("nan"))
    a = A.mark_removed(A.mark_solved(a, jnp.array([1, 2, -1, -1], jnp.int32),
                                     jnp.array([True, False, False, False]), 5), 1, True, 8)
    envs = A.to_json(a)
    json.dumps(envs, allow_nan=False)  # JSON-writable (no inf / NaN)
    assert [e["env_id"] for e in envs] == [0, 1, 2]
    assert [e["parent_id"] for e in envs] == [None, 0, 1]
    assert [e["admitted"] for e in envs] == [0, 3, 7]
    assert [e["removed"] for e in envs] == [None, 8, None]
    assert [e["solved"] for e in envs] == [None, 5, None]
    assert [e["admission_score"] for e in envs] == [None, 12.5, None]  # -inf / NaN: None
    assert envs[2]["env"] == terrain.describe(PITS)


@pytest.mark.parametrize("capacity", [1, 2])
def test_a_tiny_archive_holds_at_most_its_capacity(capacity):
    a = A.new(capacity, ROOT)
    for r in (1.0, 2.0, 3.0):
        a = _insert(a, terrain.make(roughness=r))
    assert int(a.count) == capacity and a.mask.tolist() == [True] * capacity
