"""The morphology history of a run: every body in every population, every generation, with fitness.

The runner calls ``HistoryWriter.append(state)`` after every generation (and once for the initial
population), which appends one fixed-size float32 record per population to
``RUN_DIR/morphologies.bin``::

    [P, generation, env_id, slot, fitness (P), legs (P * 8)]        (4 + 9 P float32)

For Static and RRI there is one population (env_id 0, slot 0); for POET one record per *active*
pair (its environment id and slot). Cost: 36 bytes per body, one record of P bodies per active
population per generation: a paper Static / RRI run (1000 generations) writes ~7 MB, a paper POET
run at most 20 x that (~140 MB, 20 active pairs throughout). Generation 0 is the initial
population (fitness -inf: not evaluated yet). The bodies recorded are the survivors of each
generation (children that lose their crowding competition are not recorded).

The file is append-only and self-describing (P is the first entry of every record); a record cut
short by a kill is ignored by ``load`` and removed by ``truncate``, which the runner calls on
resume (keeping the records of generations <= the checkpoint's generation, like metrics.jsonl).

"Tracked" population (the paper follows the first, flat POET pair): per generation the record with
the smallest environment id, i.e. the oldest active pair, the same pair whose diversity the runner
logs in metrics.jsonl (``diversity_env_id``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from poetjax.runfiles import MORPHOLOGIES_FILE

_HEAD = 4


class History(NamedTuple):
    """Records in file order (R records): generation, env_id, slot (R,) int64; fitness (R, P)
    float32 (-inf: not evaluated); legs (R, P, 8) float32 pixels."""

    generation: np.ndarray
    env_id: np.ndarray
    slot: np.ndarray
    fitness: np.ndarray
    legs: np.ndarray

    @property
    def pop_size(self) -> int:
        return int(self.legs.shape[1])

    def tracked(self) -> "History":
        """One record per generation (ascending): the one with the smallest env_id."""
        order = np.lexsort((self.env_id, self.generation))
        g = self.generation[order]
        first = np.ones(len(g), bool)
        first[1:] = g[1:] != g[:-1]
        return self.select(order[first])

    def select(self, idx) -> "History":
        return History(*(a[idx] for a in self))

    def bodies(self, include_initial: bool = True):
        """Every recorded body, flattened: (legs (N, 8), fitness (N,), generation (N,))."""
        keep = np.ones(len(self.generation), bool) if include_initial else self.generation > 0
        h = self.select(keep)
        p = h.pop_size
        return (h.legs.reshape(-1, 8), h.fitness.reshape(-1),
                np.repeat(h.generation, p))


def populations(state):
    """The (env_id, slot, legs (P, 8), fitness (P,)) of every active population of a method state
    (POETState: its active pairs; Static / RRI states: their one population)."""
    legs = np.asarray(state.pop.legs)
    fitness = np.asarray(state.pop.fitness)
    if legs.ndim == 2:
        return [(0, 0, legs, fitness)]
    active = np.asarray(state.active)
    env_id = np.asarray(state.env_id)
    return [(int(env_id[i]), int(i), legs[i], fitness[i]) for i in np.flatnonzero(active)]


def _records(state) -> np.ndarray:
    gen = int(np.asarray(state.generation))
    rows = []
    for env_id, slot, legs, fitness in populations(state):
        p = legs.shape[0]
        rows.append(np.concatenate([np.array([p, gen, env_id, slot], np.float32),
                                    fitness.astype(np.float32), legs.astype(np.float32).ravel()]))
    return np.stack(rows)


class HistoryWriter:
    """Appends ``state``'s populations to ``run_dir/morphologies.bin`` (opened per call)."""

    def __init__(self, run_dir, fresh: bool = False):
        self.path = Path(run_dir) / MORPHOLOGIES_FILE
        if fresh:
            self.path.write_bytes(b"")

    def append(self, state) -> None:
        with open(self.path, "ab") as f:
            f.write(_records(state).tobytes())


def _read(path: Path) -> np.ndarray:
    raw = np.fromfile(path, np.float32) if path.exists() else np.zeros(0, np.float32)
    if raw.size == 0:
        return raw.reshape(0, _HEAD)
    p = int(raw[0])
    n = _HEAD + 9 * p
    return raw[: (raw.size // n) * n].reshape(-1, n)


def load(run_dir) -> History:
    """The history of a run directory (empty arrays when there is none)."""
    rec = _read(Path(run_dir) / MORPHOLOGIES_FILE)
    p = int(rec[0, 0]) if len(rec) else 0
    return History(generation=rec[:, 1].astype(np.int64), env_id=rec[:, 2].astype(np.int64),
                   slot=rec[:, 3].astype(np.int64), fitness=rec[:, _HEAD:_HEAD + p].copy(),
                   legs=rec[:, _HEAD + p:].reshape(len(rec), p, 8).copy())


def truncate(run_dir, generation: int) -> int:
    """Keep the complete records of generations <= ``generation`` (atomically); returns how many."""
    path = Path(run_dir) / MORPHOLOGIES_FILE
    if not path.exists():
        return 0
    rec = _read(path)
    rec = rec[rec[:, 1] <= generation] if len(rec) else rec
    tmp = path.with_name(f".{path.name}.tmp")
    rec.astype(np.float32).tofile(tmp)
    os.replace(tmp, path)
    return len(rec)
