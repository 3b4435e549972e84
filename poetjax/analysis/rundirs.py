"""Reading a run directory (``poetjax.runfiles``: config.json, metrics.jsonl,
final_population.npz, morphologies.bin) into one ``Run`` record for the analysis."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from poetjax import runfiles
from poetjax.analysis import history as _history
from poetjax.analysis import suites
from poetjax.stand_in import evaluation_of

METHOD_ORDER = ("static", "rri", "poet")
METHOD_LABELS = {"static": "Static", "rri": "RRI", "poet": "POET",
                 "static-es": "Static + ES (fixed body)", "rri-es": "RRI + ES (fixed body)",
                 "poet-es": "POET + ES (fixed body)"}


class Run(NamedTuple):
    """path; method ('static' | 'rri' | 'poet', '-es' for ES runs); seed; preset; evaluation
    ('physics' | 'stand-in', ``poetjax.stand_in``); max_steps; rollouts; pop_size; config
    (config.json's dict); metrics (list of metrics.jsonl records); final (the arrays of
    final_population.npz); history (``history.History``)."""

    path: Path
    method: str
    seed: int
    preset: str
    evaluation: str
    max_steps: int
    rollouts: int
    pop_size: int
    config: dict
    metrics: list
    final: dict
    history: _history.History

    @property
    def fake_eval(self) -> bool:
        """Whether the run used the stand-in evaluation (results.json's ``fake_eval``)."""
        return self.evaluation == "stand-in"

    @property
    def label(self) -> str:
        return f"{METHOD_LABELS.get(self.method, self.method)} seed {self.seed}"

    @property
    def generations(self) -> int:
        return int(self.metrics[-1]["generation"]) if self.metrics else 0

    def diversity_curve(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(generation (G,), evaluations (G,), diversity (G,)) from metrics.jsonl: the population's
        (POET: the oldest, flat pair's) diversity after every generation."""
        g = np.array([r["generation"] for r in self.metrics], np.int64)
        e = np.array([r["evaluations"] for r in self.metrics], np.int64)
        d = np.array([np.nan if r.get("diversity") is None else r["diversity"]
                      for r in self.metrics], np.float64)
        return g, e, d

    def environments(self) -> dict | None:
        """POET's environments over the run, from metrics.jsonl's creation records (None for
        Static and RRI): creation steps, child environments created (mutations of eligible
        parents), those that passed the minimal criterion, those admitted beyond the root(s), those
        removed, and the last ANNECS and archive size."""
        if not self.method.startswith("poet"):
            return None
        made = [r["creation"] for r in self.metrics if r.get("create") and "creation" in r]
        last = self.metrics[-1] if self.metrics else {}
        return {"creation_steps": len(made),
                "created": sum(int(c["children_valid"]) for c in made),
                "passed_mc": sum(int(c["children_passed"]) for c in made),
                "admitted_beyond_root": sum(int(c["admitted"]) for c in made),
                "removed": sum(int(c["removed"]) for c in made),
                "annecs": int(last.get("annecs", 0)),
                "archive_size": int(last.get("archive_size", 0))}

    def tracked_population(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(weights (P, W), legs (P, 8), fitness (P,)) of the final population that the paper
        follows: the only one (Static, RRI) or POET's oldest active pair (the flat root's)."""
        w, legs, fit = self.final["weights"], self.final["legs"], self.final["fitness"]
        if w.ndim == 2:
            return w, legs, fit
        i = int(np.argmin(self.final["env_id"]))
        return w[i], legs[i], fit[i]

    def own_environments(self):
        """(EnvParams [n] of the run's final environments, population index (n,) into
        ``populations()``): Static its flat environment, RRI its five, POET its active pairs'."""
        f = np.asarray(self.final["env_features"], np.float32).reshape(-1, 8)
        pop_index = (np.arange(len(f)) if self.final["weights"].ndim == 3
                     else np.zeros(len(f), np.int64))
        return suites.params_from_features(f), pop_index

    def populations(self) -> tuple[np.ndarray, np.ndarray]:
        """(weights (n, P, W), legs (n, P, 8)) of every final population (n = 1 except POET)."""
        w, legs = self.final["weights"], self.final["legs"]
        return (w, legs) if w.ndim == 3 else (w[None], legs[None])


def load(run_dir) -> Run:
    """Read one run directory; raises FileNotFoundError naming the missing file."""
    path = Path(run_dir)
    if not (path / runfiles.CONFIG_FILE).exists():
        raise FileNotFoundError(f"{path}: no config.json (not a run directory)")
    config = runfiles.read_config(path)
    final_path = path / runfiles.FINAL_FILE
    if not final_path.exists():
        raise FileNotFoundError(f"{path}: no final_population.npz (the run has not finished; "
                                f"resume it with --resume {path})")
    metrics = runfiles.read_metrics(path)
    with np.load(final_path) as z:
        final = {k: z[k] for k in z.files}
    run = config["run"]
    ga = config["config"]["ga"]
    optimizer = config["config"].get("optimizer", "ga")  # ES runs are their own method variant
    method = config["method"] if optimizer == "ga" else f"{config['method']}-{optimizer}"
    return Run(path=path, method=method, seed=int(run["seed"]), preset=run["preset"],
               evaluation=evaluation_of(run), max_steps=int(run["max_steps"]),
               rollouts=int(ga.get("rollouts", 4)), pop_size=int(ga["pop_size"]), config=config,
               metrics=metrics, final=final, history=_history.load(path))


def by_method(runs) -> dict[str, list[Run]]:
    """{method: runs (by seed)} in the paper's order (Static, RRI, POET), methods present only."""
    out = {}
    for m in METHOD_ORDER + tuple(sorted({r.method for r in runs} - set(METHOD_ORDER))):
        rs = sorted((r for r in runs if r.method == m), key=lambda r: r.seed)
        if rs:
            out[m] = rs
    return out


def expand(paths) -> list[Path]:
    """Run directories from ``paths``: each a run directory itself, or a folder of them, and
    finished (with final_population.npz); SystemExit naming the first that is neither."""
    out = []
    for p in map(Path, paths):
        if (p / runfiles.CONFIG_FILE).exists():
            out.append(p)
        elif p.is_dir():
            subs = sorted(q for q in p.iterdir() if (q / runfiles.CONFIG_FILE).exists())
            if not subs:
                raise SystemExit(f"{p}: neither a run directory nor a folder of them")
            out.extend(subs)
        else:
            raise SystemExit(f"{p}: no such run directory")
    for d in out:
        if not (d / runfiles.FINAL_FILE).exists():
            raise SystemExit(f"{d}: no final_population.npz (the run has not finished; resume "
                             f"it with --resume {d})")
    return out
