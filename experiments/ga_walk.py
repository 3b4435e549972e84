"""`python -m experiments.ga_walk`: does the paper's GA evolve walkers? Summary, curves, best walker.

Usage::

    python -m experiments.static --preset cpu --seed 0 --out runs/ga_walk/s0     # the runs
    python -m experiments.ga_walk runs/ga_walk/s0 runs/ga_walk/s1 --out docs/ga_walk --export

Reads Static run directories (any preset; each may still be running or be resumed later) and
writes under ``--out``:

* ``summary.json``: per run ``seed``, its settings (population, horizon, rollouts, initial
  weight bound, survivor selection ``crowding``), ``generations``, ``first_generation_200`` (the
  first generation whose fresh best reached ``CRITERION``, or null), ``final_fresh_best``,
  ``best_fresh_best``, ``env_steps`` and ``wall_seconds`` summed over its records, ``legs`` (8,)
  of the last generation's best body, ``spans`` (per ``SPAN`` generations: the fresh best's
  median and maximum, the mean's median, the hours), ``machines`` (from its starts.jsonl: each
  start's generation, CPU model, vector extension, devices; XLA:CPU's round-off depends on the
  CPU) and ``trend`` (the fresh best's robust slope
  over the last ``TREND_WINDOW`` generations, from their latest level shift where there is one,
  and where that line reaches the criterion, in
  generations and in hours at the window's median generation step);
* ``curves.png``: best, mean and fresh best fitness per generation of every run (with each
  run's trend line over its window), and the fresh best against the hours of each run's
  generation steps;
* with ``--export``: ``walker.npz`` (``weights`` (2720,), ``legs`` (8,)): of the run with the
  highest fresh best (or ``--walker-from RUN``), the population of its latest checkpoint's
  ``TOP`` fittest individuals re-scored with 4 fresh 1000-step rollouts, the best of them;
  then checked on 4 more fresh 1000-step rollouts with a key neither the run nor the choice
  saw (``walker.json``, as ``experiments.walker_check`` writes it) and drawn (``walker.gif``);
* with ``--box2d``: ``box2d.json``: the same run's ``TOP`` fittest, each with its own legs, on 4
  fresh 1000-step rollouts in poetjax and 4 episodes in gymnasium's Box2D walker
  (``box2d_walker.ParityWalker(legs=)``, exactly flat ground), from gymnasium's own spawn
  (``box2d``) and from poetjax's start, every joint satisfied (``box2d_assembled``), and the
  ``LIMP`` fittest bodies' limp collapse (zero torque, ``parity.limp_walker``) in both (``limp``):
  is where the GA stands the physics' doing?

A record's ``fresh_best`` is the best individual going into that generation re-evaluated with
at least 4 new rollouts (the GA's first step, with ``GAConfig.fresh_copies`` extra copies where
the run evaluates fewer; ``GenStats.fresh_best``): what POET would score.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from poetjax import runfiles

CRITERION = 200.0  # POET's reproduction criterion: a fresh 4-rollout mean above it
TOP = 8  # individuals of the latest checkpoint re-scored to choose the exported walker
CHOICE_SEED, CHECK_SEED = 1_000_003, 2_000_003  # keys no run uses (runs fold method ids in)
LIMP = 3  # bodies of ``box2d_compare`` whose limp collapse is compared
TREND_WINDOW = 100  # generations (the latest) the fresh best's trend is fitted over
TREND_MIN = 20  # fewer fresh-best records than this: no trend
SPAN = 40  # generations per row of a run's ``spans`` (the tables of docs/ga_walk/README.md)


def labels(runs: list[Path]) -> list[str]:
    """One name per run directory: its own name, or ``<study>/<name>`` where two runs share a
    name (``docs/study_cpu/runs/static-seed0`` beside ``docs/ga_walk/runs/static-seed0``)."""
    names = [d.name for d in runs]
    return [f"{d.resolve().parent.parent.name}/{d.name}" if names.count(d.name) > 1 else d.name
            for d in runs]


def trend(generations, fresh, seconds, window: int = TREND_WINDOW) -> dict | None:
    """The fresh best's trend over the last ``window`` generations, from their ``level_shift``
    where there is one (``level_shift``: its generation, else None): the Theil-Sen slope (robust to
    the fresh best's rollout noise and to a lone lucky generation) with its 95 % interval, per
    100 generations; the line's value at the last generation; where it reaches ``CRITERION``
    (``reaches_200_at``: a generation, or None where the interval does not put the slope above 0:
    a line indistinguishable from level extrapolates to nothing), and the hours
    left to it at the window's median ``step_seconds`` (a median: paused generations read long).
    None with fewer than ``TREND_MIN`` fresh-best records in the window."""
    from scipy import stats

    g = np.asarray(generations, np.float64)
    if g.size == 0:
        return None
    f = np.asarray([np.nan if v is None else v for v in fresh], np.float64)
    sec = np.asarray(seconds, np.float64)
    keep = g > g.max() - window
    g, f, sec = g[keep], f[keep], sec[keep]
    ok = np.isfinite(f)
    if ok.sum() < TREND_MIN:
        return None
    shift = level_shift(g[ok], f[ok])  # fit the latest regime: a climb before a level is not
    if shift is not None:  # the level's slope
        keep = g >= shift
        g, f, sec, ok = g[keep], f[keep], sec[keep], ok[keep]
    slope, icept, lo, hi = (float(v) for v in stats.theilslopes(f[ok], g[ok], alpha=0.95))
    end = float(g.max())
    at_end = icept + slope * end
    reach = None if lo <= 0 else max(end, float(np.ceil((CRITERION - icept) / slope)))
    step = float(np.median(sec))
    return {"window": [int(g.min()), int(end)], "records": int(ok.sum()),
            "level_shift": None if shift is None else int(shift),
            "slope_per_100": round(100 * slope, 2),
            "slope_per_100_95ci": [round(100 * lo, 2), round(100 * hi, 2)],
            "intercept": round(icept, 3), "fresh_best_at_end": round(at_end, 2),
            "median_step_seconds": round(step, 1),
            "reaches_200_at": None if reach is None else int(reach),
            "hours_to_200": None if reach is None else round((reach - end) * step / 3600, 1)}


SEGMENT_MIN = 10  # records of a regime before the latest one, at least (the latest: TREND_MIN)


def _cleaned(f: np.ndarray) -> np.ndarray:
    """f with its outliers (more than 4 noise scales off the local level) set to that level: the
    centred running median of 9, and for the first and last 4 records, which have no centred
    window, the Theil-Sen line through the 9 records at that end (a one-sided median would sit
    off a slope); the noise scale from successive differences, so a slope does not inflate it: a
    generation whose best fell in its fresh rollouts (a lone −100) is not a regime, at an end
    either."""
    half = 4
    n = f.size
    level = np.empty(n)
    for i in range(n):
        if half <= i < n - half:
            level[i] = np.median(f[i - half:i + half + 1])
        else:
            lo = 0 if i < half else max(0, n - 2 * half - 1)
            level[i] = _theil_sen_at(np.arange(lo, min(n, lo + 2 * half + 1)), f, i)
    d = np.diff(f)
    sigma = 1.4826 * float(np.median(np.abs(d - np.median(d)))) / np.sqrt(2) if n > 1 else 0.0
    sigma = max(sigma, 1e-6 * (1.0 + float(np.ptp(f))))
    return np.where(np.abs(f - level) > 4 * sigma, level, f)


def _theil_sen_at(idx: np.ndarray, f: np.ndarray, at: int) -> float:
    """The Theil-Sen line through (idx, f[idx]) at ``at``: the median pairwise slope and the
    median intercept, robust to a fall among the records."""
    if idx.size < 2:
        return float(f[at])
    i, j = np.triu_indices(idx.size, 1)
    slope = float(np.median((f[idx[j]] - f[idx[i]]) / (idx[j] - idx[i])))
    return float(np.median(f[idx] - slope * idx)) + slope * at


def level_shift(g: np.ndarray, f: np.ndarray, most: int = 4) -> float | None:
    """Where the fresh best's latest regime begins: of the least-squares partitions of (g, f)
    into up to ``most`` lines (outliers cleaned; each line at least ``SEGMENT_MIN`` records, the
    latest ``TREND_MIN``; dynamic programming), the one the Bayesian information criterion
    prefers (per line a slope, an intercept and a start); the generation of its latest line's
    first record, or None where one line is preferred. A climb then a level is two lines."""
    n = g.size
    if n < TREND_MIN + SEGMENT_MIN:
        return None
    y = _cleaned(f)
    x = g - g[0]
    c = [np.concatenate([[0.0], np.cumsum(v)]) for v in (np.ones(n), x, y, x * x, x * y, y * y)]

    def rss(i, j):  # residual sums of the least-squares lines through records i..j-1 (arrays)
        s0, sx, sy, sxx, sxy, syy = (v[j] - v[i] for v in c)
        vxx, vxy, vyy = sxx - sx * sx / s0, sxy - sx * sy / s0, syy - sy * sy / s0
        return np.maximum(vyy - np.where(vxx > 0, vxy * vxy / np.maximum(vxx, 1e-300), 0.0), 0.0)

    floor = 1e-9 * n * (1.0 + float(np.var(y)))  # an exact line: round-off splits nothing
    prev = np.full(n + 1, np.inf)  # prev[j]: least residual of records 0..j-1 in k-1 lines
    prev[0] = 0.0
    best, at = np.inf, None
    last = np.arange(0, n - TREND_MIN + 1)  # where the latest line may start
    for k in range(1, most + 1):
        tot = prev[last] + rss(last, np.full(last.size, n))
        b = n * np.log(max(float(np.min(tot)), floor) / n) + 3 * k * np.log(n)
        if b < best:
            best, at = b, int(last[np.argmin(tot)])
        cur = np.full(n + 1, np.inf)  # k lines, each of at least SEGMENT_MIN records
        for j in range(SEGMENT_MIN, n + 1):
            i = np.arange(0, j - SEGMENT_MIN + 1)
            cur[j] = np.min(prev[i] + rss(i, np.full(i.size, j)))
        prev = cur
    return None if not at else float(g[at])


def records(run_dir: Path) -> list[dict]:
    """The run's generation records (generation 0, the initial population's, left out)."""
    return [r for r in runfiles.read_metrics(run_dir) if r.get("generation", 0) > 0]


def spans(recs: list[dict], span: int = SPAN) -> list[dict]:
    """Per ``span`` generations of ``recs`` (1-40, 41-80, ...; the last may be shorter): the fresh
    best's median and maximum, the mean fitness's median and the summed step seconds (hours)."""
    out = []
    for a in range(0, len(recs), span):
        seg = recs[a:a + span]
        f = [r["fresh_best"] for r in seg if r.get("fresh_best") is not None]
        out.append({"generations": [seg[0]["generation"], seg[-1]["generation"]],
                    "fresh_best_median": round(float(np.median(f)), 1) if f else None,
                    "fresh_best_max": round(float(np.max(f)), 1) if f else None,
                    "mean_median": round(float(np.median([r["mean_fitness"] for r in seg])), 1),
                    "hours": round(sum(r.get("step_seconds", 0.0) for r in seg) / 3600, 2)})
    return out


def summarise(run_dir: Path, label: str | None = None, recs: list[dict] | None = None) -> dict:
    """The summary entry of one run directory (see the module docstring), named ``label``;
    ``recs``: its ``records`` where already read."""
    cfg = runfiles.read_config(run_dir)
    recs = records(run_dir) if recs is None else recs
    fresh = [r.get("fresh_best") for r in recs]
    first = next((r["generation"] for r, f in zip(recs, fresh) if f is not None and f >= CRITERION),
                 None)
    ga = cfg["config"]["ga"]
    valid = [f for f in fresh if f is not None]
    return {"run": label or run_dir.name, "path": str(run_dir), "seed": cfg["run"]["seed"],
            "preset": cfg["run"].get("preset"),
            "pop_size": ga["pop_size"], "rollouts": ga.get("rollouts", 4),
            "init_bound": ga.get("init_bound", 1.0),
            "crowding": ga.get("crowding", "deterministic"),
            "horizon": cfg["run"].get("max_steps"), "generations": len(recs),
            "first_generation_200": first,
            "final_fresh_best": recs[-1].get("fresh_best") if recs else None,
            "best_fresh_best": max(valid) if valid else None,
            "final_best": recs[-1]["best_fitness"] if recs else None,
            "env_steps": int(sum(r.get("env_steps", 0) for r in recs)),
            "wall_seconds": round(float(sum(r.get("step_seconds", 0.0) for r in recs)), 1),
            "legs": recs[-1]["best_legs"] if recs else None,
            "spans": spans(recs),
            "machines": [{k: st.get(k) for k in ("generation", "cpu", "vector_isa", "devices")}
                         for st in runfiles.read_starts(run_dir)],
            "trend": trend([r["generation"] for r in recs], fresh,
                           [r.get("step_seconds", 0.0) for r in recs])}


def plot(names: list[str], runs_records: list[list[dict]], path: Path, trends: list) -> None:
    """curves.png, one colour per run (named ``names``, as ``labels`` gives; ``runs_records``
    their ``records``): fresh best (thick), best of the generation (thin) and mean (dotted) per
    generation (left, with each run's ``trend`` from ``trends``, None for none, dashed over its
    window), and the fresh best against the hours of the run's own generation steps (right: runs
    of different settings at equal cost). One legend entry per run, one per line style."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    fig, (ax, ax_t) = plt.subplots(1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [3, 2]})
    for i, (name, recs) in enumerate(zip(names, runs_records)):
        g = [r["generation"] for r in recs]
        c = f"C{i % 10}"
        get = lambda k: [np.nan if r.get(k) is None else r[k] for r in recs]
        fresh = get("fresh_best")
        ax.plot(g, get("best_fitness"), c, lw=0.6, alpha=0.7)
        ax.plot(g, fresh, c, lw=2.0, alpha=0.7)
        ax.plot(g, get("mean_fitness"), c, lw=0.8, ls=":")
        tr = trends[i]
        if tr is not None:
            x = np.array(tr["window"], np.float64)
            ax.plot(x, tr["intercept"] + tr["slope_per_100"] / 100 * x, "k", lw=1.0, ls="--")
        hours = np.cumsum([r.get("step_seconds", 0.0) for r in recs]) / 3600.0
        last = f", trend {tr['slope_per_100']:+.1f} / 100 gen" if tr is not None else ""
        ax_t.plot(hours, fresh, c, lw=1.5, alpha=0.8, label=f"{name}{last}")
    for a in (ax, ax_t):
        a.axhline(CRITERION, color="k", lw=0.8, ls="-.")
    styles = [Line2D([], [], color="grey", lw=2.0, alpha=0.7, label="fresh best (>= 4 rollouts)"),
              Line2D([], [], color="grey", lw=0.6, label="best of the generation"),
              Line2D([], [], color="grey", lw=0.8, ls=":", label="mean"),
              Line2D([], [], color="k", lw=1.0, ls="--",
                     label=f"trend (latest regime in the last {TREND_WINDOW} generations)"),
              Line2D([], [], color="k", lw=0.8, ls="-.", label=f"POET's criterion ({CRITERION:g})")]
    ax.legend(handles=styles, fontsize=7, loc="upper left", framealpha=0.85)
    ax.set_xlabel("generation")
    ax.set_ylabel("fitness (best, mean: the run's rollouts; fresh best: >= 4)")
    ax.set_title("Static GA on flat ground: bodies and controllers evolving")
    ax.set_ylim(top=max(ax.get_ylim()[1], 1.3 * CRITERION))  # room for the legend above the curves
    ax_t.set_xlabel("hours of generation steps (summed step_seconds)")
    ax_t.set_ylabel("fresh best")
    ax_t.set_title("at equal cost (colour: run)")
    ax_t.set_ylim(ax.get_ylim())
    ax_t.legend(fontsize=6, loc="upper left", framealpha=0.85)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _latest_population(run_dir: Path):
    """(weights (P, 2720), legs (P, 8), stored fitness (P,), its generation) of the run's latest
    checkpoint."""
    import jax

    from poetjax import checkpoint
    from poetjax.methods import METHODS
    from poetjax.run import presets

    saved = runfiles.read_config(run_dir)
    method = METHODS[saved["method"]]
    cfg = presets.config_from_saved(saved["method"], saved)
    state, _ = checkpoint.restore(run_dir, method.init(jax.random.PRNGKey(0), cfg))
    return (np.asarray(state.pop.weights), np.asarray(state.pop.legs),
            np.asarray(state.pop.fitness), int(state.generation))


def _fittest(fitness: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k fittest (non-finite fitness last), fittest first."""
    return np.argsort(-np.where(np.isfinite(fitness), fitness, -np.inf))[:k]


def export(run_dir: Path, out: Path) -> dict:
    """walker.npz / .json / .gif of ``run_dir``'s best individual (see the module docstring)."""
    import jax
    import jax.numpy as jnp

    from experiments import walker_check
    from poetjax import env, evaluate, terrain

    weights, legs, fitness, _ = _latest_population(run_dir)
    top = _fittest(fitness, TOP)
    print(f"[ga_walk] re-scoring the {len(top)} fittest of {run_dir}'s latest checkpoint "
          f"(4 fresh 1000-step rollouts each; compiling the evaluation first)", flush=True)
    score = evaluate.evaluate(jax.random.PRNGKey(CHOICE_SEED), jnp.asarray(weights[top]),
                              jnp.asarray(legs[top]), terrain.flat(), 4, env.MAX_STEPS)
    best = int(top[int(np.argmax(np.asarray(score)))])
    npz = out / "walker.npz"
    np.savez(npz, weights=weights[best].astype(np.float32), legs=legs[best].astype(np.float32))
    print(f"[ga_walk] checking individual {best} on 4 more fresh rollouts", flush=True)
    res = walker_check.main([str(npz), "--out", str(npz), "--gif", str(out / "walker.gif"),
                             "--seed", str(CHECK_SEED)])
    res.update(source=str(run_dir), individual=best,
               choice_scores=[float(v) for v in np.asarray(score)])
    runfiles.write_json_atomic(npz.with_suffix(".json"), res)
    return res


def box2d_compare(run_dir: Path, out: Path, rollouts: int = 4) -> dict:
    """``box2d.json`` of ``run_dir`` (see the module docstring): per individual its legs, stored
    fitness and both simulators' returns, final hull x and falls; the medians of both."""
    import jax
    import jax.numpy as jnp

    from experiments import box2d_walker as b2
    from experiments import parity
    from poetjax import env, evaluate, terrain, walker

    weights, legs, fitness, generation = _latest_population(run_dir)
    top = _fittest(fitness, TOP)
    print(f"[ga_walk] {len(top)} fittest of {run_dir}'s checkpoint {generation}: {rollouts} "
          f"rollouts each in poetjax (compiling the evaluation first) and in gymnasium's Box2D",
          flush=True)
    st = evaluate.episodes(jax.random.PRNGKey(CHECK_SEED), jnp.asarray(weights[top]),
                           jnp.asarray(legs[top]), terrain.flat(), rollouts, env.MAX_STEPS)
    starts = {"box2d": None, "box2d_assembled": walker.CONTACT_SKIN + 0.01}  # parity's clearance
    tasks = [t for i in top for a in starts.values() for t in b2.controller_tasks(
        [weights[i]] * rollouts, range(CHECK_SEED, CHECK_SEED + rollouts), "flat", legs=legs[i],
        assembled=a)]
    eps = iter(b2.episodes(tasks))
    rows = []
    for n, i in enumerate(top):
        row = {"individual": int(i), "legs": legs[i].tolist(), "fitness": float(fitness[i]),
               "poetjax": {"returns": np.asarray(st.ret[n], np.float64).tolist(),
                           "final_x": np.asarray(st.final_x[n], np.float64).tolist(),
                           "fell": np.asarray(st.fell[n]).tolist()}}
        for name in starts:
            box = [next(eps) for _ in range(rollouts)]
            row[name] = {"returns": [e["ret"] for e in box], "final_x": [e["final_x"] for e in box],
                         "fell": [bool(e["fell"]) for e in box]}
        rows.append(row)
    mean = {k: [float(np.mean(r[k]["returns"])) for r in rows] for k in ("poetjax", *starts)}
    limp = [{"individual": int(i), "legs": legs[i].tolist(), **parity.limp_walker(legs=legs[i])}
            for i in top[:LIMP]]
    res = {"source": str(run_dir), "generation": generation, "rollouts": rollouts,
           "steps": env.MAX_STEPS, "eval_seed": CHECK_SEED, "individuals": rows, "limp": limp,
           "median_mean_return": {k: float(np.median(v)) for k, v in mean.items()}}
    runfiles.write_json_atomic(out / "box2d.json", res)
    for r, a, b, c in zip(rows, mean["poetjax"], mean["box2d"], mean["box2d_assembled"]):
        print(f"[ga_walk] individual {r['individual']:3d} (stored {r['fitness']:6.1f}): poetjax "
              f"{a:7.1f}, Box2D {b:7.1f} (from poetjax's start {c:7.1f})", flush=True)
    return res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="Static run directories")
    ap.add_argument("--out", type=Path, required=True, help="directory for the summary and plots")
    ap.add_argument("--export", action="store_true", help="also export and check the best walker")
    ap.add_argument("--walker-from", type=Path, default=None, metavar="RUN",
                    help="the run --export / --box2d take their walkers from (one of the runs; "
                         "default: the run with the highest fresh best)")
    ap.add_argument("--box2d", action="store_true", help="also score the best run's fittest in "
                    "gymnasium's Box2D walker with their legs (box2d.json)")
    a = ap.parse_args(argv)
    for d in a.runs:
        if not (d / runfiles.CONFIG_FILE).is_file():
            ap.error(f"{d} is invalid: not a run directory (no {runfiles.CONFIG_FILE})")
    if a.walker_from is not None and a.walker_from.resolve() not in [d.resolve() for d in a.runs]:
        ap.error(f"--walker-from {a.walker_from} is invalid: must be one of the runs given")
    a.out.mkdir(parents=True, exist_ok=True)
    names = labels(a.runs)
    recs = [records(d) for d in a.runs]
    summary = {"criterion": CRITERION,
               "runs": [summarise(d, n, r) for d, n, r in zip(a.runs, names, recs)]}
    old = a.out / "summary.json"  # a walker exported before stays recorded until the next export
    if old.is_file():
        kept = json.loads(old.read_text())
        summary.update({k: kept[k] for k in ("walker", "box2d") if k in kept})
    plot(names, recs, a.out / "curves.png", [r["trend"] for r in summary["runs"]])
    if a.export or a.box2d:
        from poetjax import compile_cache

        compile_cache.enable()
        source = a.walker_from or max(zip(a.runs, summary["runs"]),
                                      key=lambda p: p[1]["best_fresh_best"] or -np.inf)[0]
        if a.export:
            summary["walker"] = export(source, a.out)
        if a.box2d:
            summary["box2d"] = box2d_compare(source, a.out)["median_mean_return"]
    runfiles.write_json_atomic(a.out / "summary.json", summary)
    for r in summary["runs"]:
        print(f"[ga_walk] {r['run']}: seed {r['seed']}, P {r['pop_size']}, {r['generations']} "
              f"generations, fresh best {r['final_fresh_best']} (max {r['best_fresh_best']}), "
              f"first >= 200 at {r['first_generation_200']}, {r['env_steps']:.3g} env-steps, "
              f"{r['wall_seconds'] / 3600:.2f} h", flush=True)
    return summary


if __name__ == "__main__":
    main()
