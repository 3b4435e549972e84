"""POET's environment archive and lineage: one pytree of fixed capacity C, with pure updates.

Environment ids are archive rows: the root (flat) environment is id 0, the n-th admitted child id
n. Row i holds environment i's feature vector and full ``EnvParams`` and its lineage: parent id,
generation admitted, generation removed from the active pairs (-1: still active / never),
generation first solved (-1: never) and the score it was admitted with. ``annecs`` is the number
of admitted (non-root) environments solved at some point (Wang et al. 2020); it never decreases.

Every function returns a new ``Archive`` (jittable, no side effects): ``new``, ``has_room``,
``insert``, ``mark_removed``, ``mark_solved``; ``to_json`` is the host-side lineage.json list.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from poetjax import terrain
from poetjax.jsonable import finite_or_none
from poetjax.poet.slots import broadcast, pad_env, put, take
from poetjax.terrain import EnvParams


@flax.struct.dataclass
class Archive:
    """Every environment ever admitted, C = capacity rows (rows >= ``count`` are unused).

    features (C, 8) float32 (``terrain.feature_vector``); mask (C,) bool (row used); count ()
    int32; env [C] EnvParams (unused rows: ``pad_env``); parent, admitted, removed, solved (C,)
    int32 (-1: none); score (C,) float32 admission score (-inf: none, e.g. the root); annecs ()
    int32.
    """

    features: jax.Array
    mask: jax.Array
    count: jax.Array
    env: EnvParams
    parent: jax.Array
    admitted: jax.Array
    removed: jax.Array
    solved: jax.Array
    score: jax.Array
    annecs: jax.Array

    @property
    def capacity(self) -> int:
        return self.mask.shape[0]


def new(capacity: int, root: EnvParams) -> Archive:
    """An archive of ``capacity`` rows holding only ``root`` (id 0, admitted at generation 0)."""
    c = capacity
    neg1 = jnp.full((c,), -1, jnp.int32)
    return Archive(
        features=jnp.zeros((c, 8), jnp.float32).at[0].set(terrain.feature_vector(root)),
        mask=jnp.zeros((c,), bool).at[0].set(True),
        count=jnp.int32(1),
        env=put(broadcast(pad_env(), c), 0, root),
        parent=neg1, admitted=neg1.at[0].set(0), removed=neg1, solved=neg1,
        score=jnp.full((c,), -jnp.inf, jnp.float32),
        annecs=jnp.int32(0))


def has_room(archive: Archive) -> jax.Array:
    """() bool: a row is free for one more environment."""
    return archive.count < archive.capacity


def insert(archive: Archive, do, features, env: EnvParams, parent, generation, score) -> Archive:
    """Append one environment as id ``archive.count`` where ``do`` and the archive has room
    (``has_room``), else return the archive unchanged. do () bool; features (8,); env one
    EnvParams; parent, generation () int32; score () float32."""
    do = do & has_room(archive)
    row = jnp.where(do, archive.count, archive.capacity)  # out of bounds = dropped
    return archive.replace(
        features=archive.features.at[row].set(features, mode="drop"),
        mask=archive.mask.at[row].set(True, mode="drop"),
        count=archive.count + do.astype(jnp.int32),
        env=jax.tree.map(lambda x, v: x.at[row].set(v, mode="drop"), archive.env, env),
        parent=archive.parent.at[row].set(parent, mode="drop"),
        admitted=archive.admitted.at[row].set(generation, mode="drop"),
        score=archive.score.at[row].set(score, mode="drop"))


def mark_removed(archive: Archive, env_id, do, generation) -> Archive:
    """Record that environment ``env_id`` left the active pairs at ``generation`` where ``do``."""
    return archive.replace(removed=archive.removed.at[
        jnp.where(do, env_id, archive.capacity)].set(generation, mode="drop"))


def mark_solved(archive: Archive, env_ids, solved, generation) -> Archive:
    """Record, once, the generation at which each admitted (non-root) environment is first solved.

    env_ids (M,) int32 ids of the pair slots (-1: padding); solved (M,) bool: the slot's pair is
    active and solved now. Updates ``solved`` (first time only) and ``annecs``.
    """
    c = archive.capacity
    solved = solved & (env_ids > 0)
    first = solved & (archive.solved[jnp.clip(env_ids, 0, c - 1)] < 0)
    solved_gen = archive.solved.at[jnp.where(first, env_ids, c)].set(generation, mode="drop")
    annecs = jnp.sum((solved_gen >= 0) & (jnp.arange(c) > 0), dtype=jnp.int32)
    return archive.replace(solved=solved_gen, annecs=annecs)


def to_json(archive: Archive) -> list:
    """lineage.json's ``environments``: every admitted environment with its parent, generation
    admitted / removed / first solved (None: never), admission score and parameters."""
    a = jax.tree.map(np.asarray, archive)

    def opt(v):
        return None if v < 0 else int(v)

    return [{"env_id": i, "parent_id": opt(a.parent[i]), "admitted": int(a.admitted[i]),
             "removed": opt(a.removed[i]), "solved": opt(a.solved[i]),
             "admission_score": finite_or_none(a.score[i]),
             "env": terrain.describe(take(a.env, i))}
            for i in range(int(a.count))]
