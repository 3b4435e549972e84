"""Host-side records of a POET run (JSON-friendly): one metrics.jsonl record per generation
(``to_json``), lineage.json (``lineage``), final_population.npz (``final_arrays``) and the
runner's progress fragment (``progress``)."""

from __future__ import annotations

import jax
import numpy as np

from poetjax import terrain
from poetjax.jsonable import finite_or_none as _num
from poetjax.poet import archive as archive_lib
from poetjax.poet.slots import take
from poetjax.poet.state import POETState
from poetjax.terrain import EnvParams


def _env_at(env_np: EnvParams, i: int) -> dict:
    """``terrain.describe`` of slot ``i`` of a batched EnvParams."""
    return terrain.describe(take(env_np, i))


def to_json(state: POETState, metrics: dict) -> dict:
    """One metrics.jsonl record: scalars, evaluations by kind, and per active pair its env params,
    score, training fitness and diversity; creation details when a creation happened."""
    m = jax.tree.map(np.asarray, metrics)
    env_np = jax.tree.map(np.asarray, state.env)
    pairs = []
    for i in np.flatnonzero(m["pair_active"]):
        pairs.append({
            "slot": int(i), "env_id": int(m["pair_env_id"][i]),
            "parent_id": int(m["pair_parent_id"][i]), "env": _env_at(env_np, i),
            "score": _num(m["pair_score"][i]), "train_best": _num(m["pair_train_best"][i]),
            "train_mean": _num(m["pair_train_mean"][i]), "diversity": _num(m["pair_diversity"][i]),
        })
    rec = {
        "generation": int(m["generation"]), "evaluations": int(m["evaluations"]),
        "evaluations_by_kind": {"training": int(m["evals_train"]),
                                "transfer": int(m["evals_transfer"]), "mc": int(m["evals_mc"])},
        "active_pairs": int(m["active_pairs"]), "best_fitness": _num(m["best_fitness"]),
        "mean_fitness": _num(m["mean_fitness"]), "diversity": _num(m["diversity"]),
        "diversity_env_id": int(m["diversity_env_id"]), "best_score": _num(m["best_score"]),
        "annecs": int(m["annecs"]), "archive_size": int(m["archive_size"]),
        "transfer": bool(m["did_transfer"]), "create": bool(m["did_create"]), "pairs": pairs,
    }
    if rec["transfer"]:
        rec["transfers"] = int(m["transfers"])
    if rec["create"]:
        rec["creation"] = {
            "eligible": int(m["eligible"]), "children_valid": int(m["children_valid"]),
            "children_passed": int(m["children_passed"]), "admitted": int(m["admitted"]),
            "removed": int(m["removed"]),
            "admitted_ids": [int(v) for v in m["admitted_ids"] if v >= 0],
            "removed_ids": [int(v) for v in m["removed_ids"] if v >= 0],
            "children": [{"parent_id": int(m["child_parent"][c]),
                          "features": [float(v) for v in m["child_features"][c]],
                          "score": _num(m["child_score"][c]), "passed": bool(m["child_passed"][c]),
                          "novelty": _num(m["child_novelty"][c])}
                         for c in np.flatnonzero(m["child_valid"])],
        }
    return rec


def lineage(state: POETState) -> dict:
    """The environment lineage (lineage.json): every admitted environment with its parent,
    generation admitted / removed / first solved (None: never), admission score and parameters
    (``archive.to_json``), and the ids of the active pairs' environments."""
    s = jax.tree.map(np.asarray, state)
    return {"method": "poet", "generation": int(s.generation), "annecs": int(s.archive.annecs),
            "active_env_ids": [int(v) for v in s.env_id[s.active]],
            "environments": archive_lib.to_json(state.archive)}


def final_arrays(state: POETState) -> dict:
    """Arrays of the active pairs for final_population.npz (pairs in slot order)."""
    s = jax.tree.map(np.asarray, state)
    a = s.active
    return {"env_id": s.env_id[a], "parent_id": s.parent_id[a], "score": s.score[a],
            "env_features": np.asarray(terrain.feature_vector(state.env))[a],
            "weights": s.pop.weights[a], "legs": s.pop.legs[a], "fitness": s.pop.fitness[a]}


def progress(metrics: dict) -> str:
    """Method-specific fragment of the runner's progress line."""
    return (f"best score {float(metrics['best_score']):.2f} | archive {int(metrics['archive_size'])}"
            + (" | transfer" if bool(metrics["did_transfer"]) else "")
            + (f" | created {int(metrics['admitted'])}" if bool(metrics["did_create"]) else ""))
