"""`python -m experiments.learn`: the same ES learning in poetjax and in gymnasium's Box2D walker.

Usage::

    python -m experiments.learn --out docs/learning/es --seeds 0,1,2 --generations 300
    python -m experiments.learn --out docs/learning/es --resume      # continue after an interruption
    python -m experiments.learn --out /tmp/l --seeds 0 --generations 2 --pairs 4 --horizon 50  # smoke

For every seed both sides run the controller-only ES of ``poetjax.es`` with the default body on
flat ground, the same ``ESConfig``, the same initial controller (``es.init(PRNGKey(seed))``), the
same perturbations (generation g uses key ``fold_in(PRNGKey(seed), g)``; its noise half is
``es.generation``'s and the numpy side draws the same eps from it), the same rollouts per
evaluation and horizon, hence the same number of episodes per generation (2K + 1 rows x rollouts):

* **poetjax**: ``es.generation`` itself, its ``eval_fn`` the batched ``evaluate.episodes`` (jitted;
  fitness = ``ordered_mean`` of the returns, as ``evaluate.evaluate``);
* **gymnasium**: ``experiments.es_numpy.update`` (the same update in numpy) over Box2D episodes on
  ``box2d_walker.ParityWalker(flat=True)`` (exactly flat ground), one worker process per core.

Per generation both record the mean controller's return (the theta the perturbations were drawn
around: ``es.generation``'s ``best_fitness``), the best, mean and median perturbation fitness,
episodes, env-steps (summed episode lengths) and wall time (cumulative; poetjax's compile time,
ahead of time on the first generation of each process, is kept apart in ``compile_s``). State is
saved after every generation (``OUT/state/<side>_seed<s>.npz``), so ``--resume`` continues an
interrupted run, or extends a finished one to a larger ``--generations``. Outputs: ``OUT/learn.json`` (config, per-seed
histories and summaries, the learning-parity check of docs/learning.md) and ``OUT/learn.png`` (mean-controller and
best-perturbation fitness against episodes and against wall time, both sides).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import io
import json
import time
from pathlib import Path

import flax.serialization
import jax
import numpy as np

from experiments import box2d_walker as b2
from experiments import es_numpy
from poetjax import compile_cache, devices, env, es, evaluate, morphology, terrain
from poetjax.runfiles import write_json_atomic
from poetjax.jsonable import jsonable
from poetjax.ordered import ordered_mean

SIDES = ("poetjax", "gymnasium")
FIELDS = ("theta_return", "pop_best", "pop_mean", "pop_median", "episodes", "env_steps", "wall_s",
          "compile_s")
# settings that must not change on --resume (generations may grow)
FIXED = ("pairs", "sigma", "learning_rate", "rollouts", "horizon", "sigma_decay", "lr_decay",
         "weight_decay", "init_std", "fall_penalty")
# what a config.json written before a setting existed meant by it
OLD_DEFAULTS = {"fall_penalty": -env.FALL_REWARD}


def training_fitness(ret, fell, fall_penalty: float):
    """The fitness the ES ranks, per episode: the return with the fall's -100 replaced by
    ``-fall_penalty`` (100: the return itself). With a small penalty a controller that moves
    forward and then falls ranks above one that stands still, while falling at once still ranks
    below standing. Works on numpy and jax arrays."""
    if fall_penalty == -env.FALL_REWARD:
        return ret
    return ret + (-env.FALL_REWARD - fall_penalty) * fell


def es_config(a) -> es.ESConfig:
    return es.ESConfig(antithetic_pairs=a.pairs, sigma=a.sigma, learning_rate=a.learning_rate,
                       sigma_decay=a.sigma_decay, lr_decay=a.lr_decay,
                       sigma_limit=min(0.01, a.sigma), lr_limit=min(0.001, a.learning_rate),
                       weight_decay=a.weight_decay, init_std=a.init_std)


def generation_key(seed: int, gen: int) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(seed), gen)


def gym_seeds(seed: int, gen: int, n: int) -> np.ndarray:
    """gymnasium episode seeds (n,) of one generation: distinct per (seed, generation)."""
    return np.random.SeedSequence([seed, gen]).generate_state(n).astype(np.int64) % (2 ** 31)


# ---- one generation per side ----------------------------------------------------------------------

class PoetjaxSide:
    """``es.generation`` with a recording eval_fn over ``evaluate.episodes``."""

    name = "poetjax"

    def __init__(self, cfg: es.ESConfig, rollouts: int, horizon: int, devices: int = 1,
                 fall_penalty: float = -env.FALL_REWARD):
        self.cfg, self.fall_penalty = cfg, fall_penalty
        self.episodes = jax.jit(functools.partial(evaluate.episodes, rollouts=rollouts,
                                                  max_steps=horizon, devices=devices))
        self.params = terrain.flat()
        self._compiled = None  # the episode program, compiled ahead of time on first use

    def init(self, seed: int):
        return es.init(jax.random.PRNGKey(seed), self.cfg)

    def step(self, state, seed: int, gen: int):
        seen = {"compile_s": 0.0}

        def eval_fn(key, weights, legs, env_params):
            if self._compiled is None:  # compile time is kept out of the generation's wall time
                print(f"[learn] the episode program ({weights.shape[0]} controllers): tracing and "
                      f"compiling it (30-90 s on a CPU, less from the compilation cache "
                      f"{compile_cache.directory()})", flush=True)
                t0 = time.perf_counter()
                self._compiled = self.episodes.lower(key, weights, legs, env_params).compile()
                seen["compile_s"] = time.perf_counter() - t0
            st = self._compiled(key, weights, legs, env_params)
            seen["length"] = st.length
            seen["f"] = ordered_mean(st.ret)  # the true return, recorded
            return ordered_mean(training_fitness(st.ret, st.fell, self.fall_penalty))

        state, _ = es.generation(generation_key(seed, gen), state, self.params, self.cfg, eval_fn)
        f = np.asarray(seen["f"], np.float64)
        k2 = 2 * self.cfg.antithetic_pairs
        return state, {"theta_return": float(f[k2]), "pop_best": float(f[:k2].max()),
                       "pop_mean": float(f[:k2].mean()), "pop_median": float(np.median(f[:k2])),
                       "env_steps": int(np.asarray(seen["length"]).sum()),
                       "episodes": int(np.asarray(seen["length"]).size),
                       "compile_s": seen["compile_s"]}

    def save(self, state) -> np.ndarray:
        return np.frombuffer(flax.serialization.to_bytes(state), np.uint8)

    def load(self, blob: np.ndarray):
        return flax.serialization.from_bytes(self.init(0), blob.tobytes())

    def theta(self, state) -> np.ndarray:
        return np.asarray(state.weights[0])


class GymnasiumSide:
    """``es_numpy.update`` over gymnasium episodes in a process pool."""

    name = "gymnasium"

    def __init__(self, cfg: es.ESConfig, rollouts: int, horizon: int, pool,
                 fall_penalty: float = -env.FALL_REWARD):
        self.cfg, self.rollouts, self.horizon, self.pool = cfg, rollouts, horizon, pool
        self.fall_penalty = fall_penalty

    def init(self, seed: int):
        theta = es.init(jax.random.PRNGKey(seed), self.cfg).weights[0]  # the poetjax side's start
        return es_numpy.NumpyES.from_weights(np.asarray(theta))

    def step(self, state, seed: int, gen: int):
        k = self.cfg.antithetic_pairs
        k_noise, _ = jax.random.split(generation_key(seed, gen))  # es.generation's split
        eps = np.asarray(es.antithetic(k_noise, k, es.sigma_at(self.cfg, state.step))[0])
        rows = es_numpy.perturbations(state.theta, eps, es_numpy.sigma_at(self.cfg, state.step))
        r = self.rollouts
        seeds = gym_seeds(seed, gen, len(rows) * r)
        tasks = [{"seed": int(seeds[i * r + j]), "terrain": "flat", "weights": rows[i],
                  "max_steps": self.horizon} for i in range(len(rows)) for j in range(r)]
        res = b2.episodes(tasks, pool=self.pool)
        ret = np.array([x["ret"] for x in res], np.float32).reshape(len(rows), r)
        fell = np.array([x["fell"] for x in res], np.float32).reshape(len(rows), r)
        f = ret.mean(1, dtype=np.float32)  # the true return, recorded
        fit = training_fitness(ret, fell, self.fall_penalty).mean(1, dtype=np.float32)
        new = es_numpy.update(state, eps, fit[:2 * k], self.cfg)
        return new, {"theta_return": float(f[2 * k]), "pop_best": float(f[:2 * k].max()),
                     "pop_mean": float(f[:2 * k].mean()), "pop_median": float(np.median(f[:2 * k])),
                     "env_steps": int(sum(x["length"] for x in res)), "episodes": len(res),
                     "compile_s": 0.0}

    def save(self, state) -> dict:
        return state.to_arrays()

    def load(self, d):
        return es_numpy.NumpyES.from_arrays(d)

    def theta(self, state) -> np.ndarray:
        return state.theta


# ---- resumable runs ------------------------------------------------------------------------------

def _state_path(out: Path, side: str, seed: int) -> Path:
    return out / "state" / f"{side}_seed{seed}.npz"


def _save(path: Path, side, state, hist: dict, gen: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = side.save(state)
    arrays = {f"hist_{k}": np.asarray(v) for k, v in hist.items()}
    arrays["generation"] = np.int64(gen)
    if isinstance(blob, dict):
        arrays.update({f"es_{k}": v for k, v in blob.items()})
    else:
        arrays["es_blob"] = blob
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(path)


def _load(path: Path, side):
    with np.load(path) as d:
        gen = int(d["generation"])
        hist = {k: list(d[f"hist_{k}"].tolist()) for k in FIELDS}
        if "es_blob" in d:
            state = side.load(d["es_blob"])
        else:
            state = side.load({k[3:]: d[k] for k in d.files if k.startswith("es_")})
    return state, hist, gen


def run_side(side, seed: int, generations: int, out: Path, resume: bool, log=print) -> dict:
    """Run (or continue) one side's ES for one seed up to ``generations``; returns its history."""
    path = _state_path(out, side.name, seed)
    if path.exists() and resume:
        state, hist, gen = _load(path, side)
    else:
        state, hist, gen = side.init(seed), {k: [] for k in FIELDS}, 0
    while gen < generations:
        t0 = time.perf_counter()
        state, rec = side.step(state, seed, gen)
        dt = time.perf_counter() - t0
        prev = {k: (hist[k][-1] if hist[k] else 0) for k in
                ("episodes", "env_steps", "wall_s", "compile_s")}
        rec["episodes"] += prev["episodes"]
        rec["env_steps"] += prev["env_steps"]
        rec["wall_s"] = prev["wall_s"] + dt - rec["compile_s"]
        rec["compile_s"] += prev["compile_s"]
        for k in FIELDS:
            hist[k].append(rec[k])
        gen += 1
        _save(path, side, state, hist, gen)
        log(f"[learn] {side.name:9s} seed {seed} gen {gen:4d}/{generations}: mean controller "
            f"{rec['theta_return']:8.2f}  best {rec['pop_best']:8.2f}  pop mean {rec['pop_mean']:8.2f}"
            f"  env-steps {rec['env_steps']:.3g}  {rec['wall_s']:7.1f} s")
    hist["final_theta"] = side.theta(state).tolist()
    return hist


def summarise(hist: dict, last: int = 5) -> dict:
    """Final mean-controller return (mean of the last ``last`` generations' values, which are
    measured before each update), best mean-controller return, final env-steps / wall time."""
    th = np.asarray(hist["theta_return"], np.float64)
    return {"generations": len(th), "final_mean_controller": float(th[-last:].mean()),
            "best_mean_controller": float(th.max()),
            "final_pop_best": float(np.mean(hist["pop_best"][-last:])),
            "episodes": int(hist["episodes"][-1]), "env_steps": int(hist["env_steps"][-1]),
            "wall_s": float(hist["wall_s"][-1]), "compile_s": float(hist["compile_s"][-1])}


def parity_check(summaries: dict) -> dict:
    """The learning-parity criterion (docs/learning.md) on the median over seeds of the final mean-controller
    return: poetjax within 20% of gymnasium, or within 10 points where both are below 50. Only the
    seeds whose two sides ran the same number of generations count (an unfinished run's report)."""
    seeds = [k for k, v in summaries.items() if all(s in v for s in SIDES)
             and len({v[s].get("generations") for s in SIDES}) == 1]
    med = {s: float(np.median([summaries[k][s]["final_mean_controller"] for k in seeds]))
           for s in SIDES if seeds}
    if len(med) < 2:
        return {"median_final_mean_controller": med, "seeds": seeds, "met": None}
    g, p = med["gymnasium"], med["poetjax"]
    if g < 50 and p < 50:
        met, rule = abs(p - g) <= 10.0, "both below 50: within 10 points"
    else:
        met, rule = abs(p - g) <= 0.2 * abs(g), "within 20% of gymnasium"
    return {"median_final_mean_controller": med, "seeds": seeds, "rule": rule, "met": bool(met)}


def plot(results: dict, path: Path) -> None:
    """One PNG: mean-controller (solid) and best-perturbation (dashed) fitness vs episodes (left)
    and vs wall time (right), poetjax in blue, gymnasium in orange, one line per seed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    colour = {"poetjax": "tab:blue", "gymnasium": "tab:orange"}
    for seed, per in results.items():
        for side, h in per.items():
            for ax, xk in zip(axes, ("episodes", "wall_s")):
                x = np.asarray(h[xk], np.float64)
                ax.plot(x, h["theta_return"], color=colour[side], lw=1.4,
                        label=f"{side} mean controller" if seed == min(results) else None)
                ax.plot(x, h["pop_best"], color=colour[side], lw=0.8, ls="--",
                        label=f"{side} best perturbation" if seed == min(results) else None)
    axes[0].set_xlabel("episodes")
    axes[1].set_xlabel("wall time (s)")
    axes[0].set_ylabel("fitness (mean return)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"ES on flat ground, default body: poetjax vs gymnasium Box2D "
                 f"({len(results)} seed{'s' if len(results) > 1 else ''})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="output folder (state/, learn.json, learn.png)")
    ap.add_argument("--seeds", default="0", help="comma-separated seeds (default 0)")
    ap.add_argument("--generations", type=int, default=100)
    ap.add_argument("--pairs", type=int, default=32, help="antithetic pairs K (2K + 1 rows)")
    ap.add_argument("--sigma", type=float, default=0.1)
    ap.add_argument("--learning-rate", type=float, default=0.01)
    ap.add_argument("--sigma-decay", type=float, default=es.ESConfig.sigma_decay)
    ap.add_argument("--lr-decay", type=float, default=es.ESConfig.lr_decay)
    ap.add_argument("--weight-decay", type=float, default=es.ESConfig.weight_decay)
    ap.add_argument("--init-std", type=float, default=es.ESConfig.init_std)
    ap.add_argument("--rollouts", type=int, default=1, help="episodes per evaluation")
    ap.add_argument("--horizon", type=int, default=1000, help="steps per episode (<= 1000)")
    ap.add_argument("--fall-penalty", type=float, default=-env.FALL_REWARD, metavar="P",
                    help="the ES ranks returns whose fall costs -P instead of -100 (default 100: "
                         "the return; recorded returns are always the true ones)")
    ap.add_argument("--sides", default=",".join(SIDES), help="poetjax,gymnasium or one of them")
    ap.add_argument("--processes", type=int, default=None,
                    help="gymnasium worker processes (default: one per core)")
    ap.add_argument("--devices", type=int, default=None, metavar="N",
                    help="poetjax's host devices (default: one per core; the episodes of a generation "
                         "are split over them; recorded, a resume must use the same count)")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/state")
    ap.add_argument("--report", action="store_true",
                    help="run nothing: write learn.json / learn.png from OUT/state as it is (an "
                         "unfinished run's seeds and sides so far)")
    a = ap.parse_args(argv)
    try:
        a.seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--seeds = {a.seeds!r} is invalid: must be comma-separated ints")
    a.sides = [s.strip() for s in a.sides.split(",") if s.strip()]
    for s in a.sides:
        if s not in SIDES:
            ap.error(f"--sides: {s!r} is invalid: must be among {SIDES}")
    if not a.seeds or len(set(a.seeds)) != len(a.seeds) or min(a.seeds) < 0:
        ap.error(f"--seeds = {a.seeds} is invalid: must be distinct ints >= 0")
    for name, lo in (("generations", 1), ("pairs", 1), ("rollouts", 1), ("horizon", 1)):
        if getattr(a, name) < lo:
            ap.error(f"--{name} = {getattr(a, name)} is invalid: must be an int >= {lo}")
    if a.horizon > b2.MAX_STEPS:
        ap.error(f"--horizon = {a.horizon} is invalid: must be <= {b2.MAX_STEPS}")
    if a.devices is not None and a.devices < 1:
        ap.error(f"--devices = {a.devices} is invalid: must be an int >= 1")
    if not 0.0 <= a.fall_penalty <= -env.FALL_REWARD:
        ap.error(f"--fall-penalty = {a.fall_penalty} is invalid: must be in [0, {-env.FALL_REWARD:g}]")
    if a.processes is not None and a.processes < 1:
        ap.error(f"--processes = {a.processes} is invalid: must be >= 1")
    try:
        es_config(a)
    except ValueError as e:
        ap.error(str(e))
    return a


def main(argv=None) -> dict:
    a = parse(argv)
    a.devices = devices.use_all_cores(a.devices)  # before jax starts: one host device per core
    compile_cache.enable()  # a rerun or --resume loads the episode program
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {k: getattr(a, k) for k in FIXED}
    if "poetjax" in a.sides:  # the float32 round-off of poetjax's episodes depends on the split
        settings["devices"] = a.devices
    cfg_path = out / "config.json"
    if a.report:  # the saved settings, whatever the command line says
        if not cfg_path.exists():
            raise SystemExit(f"--report: {out} holds no run (no config.json)")
        for k, v in json.loads(cfg_path.read_text()).items():
            setattr(a, k, v)
        settings = {k: getattr(a, k) for k in settings}
        a.resume = True
    saved: dict = {}
    if cfg_path.exists():
        saved = json.loads(cfg_path.read_text())
        if not a.resume:
            raise SystemExit(f"{out} holds a run: pass --resume to continue it, or use another --out")
        was = {k: saved.get(k, OLD_DEFAULTS.get(k)) for k in settings}
        diff = {k: (was[k], v) for k, v in settings.items()
                if was[k] != v and not (k == "devices" and k not in saved)}
        if diff:
            raise SystemExit(f"--resume with different settings (saved, requested): {diff}")
    write_json_atomic(cfg_path, {**saved, **settings})  # a one-side resume keeps the other's
    cfg = es_config(a)
    results: dict = {}
    pool = b2.make_pool(a.processes) if "gymnasium" in a.sides and not a.report else None
    try:
        sides = []
        if "poetjax" in a.sides:
            sides.append(PoetjaxSide(cfg, a.rollouts, a.horizon, a.devices, a.fall_penalty))
        if "gymnasium" in a.sides:
            sides.append(GymnasiumSide(cfg, a.rollouts, a.horizon, pool, a.fall_penalty))
        for seed in a.seeds:
            per = {}
            for side in sides:
                if a.report and not _state_path(out, side.name, seed).exists():
                    continue
                per[side.name] = run_side(side, seed, 0 if a.report else a.generations, out,
                                          a.resume)
            if per:
                results[seed] = per
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    summaries = {s: {side: summarise(h) for side, h in per.items()} for s, per in results.items()}
    done = [len(h["theta_return"]) for per in results.values() for h in per.values()]
    doc = {"config": {**settings, "generations": max(done) if a.report and done else a.generations,
                      "seeds": a.seeds, "report_only": bool(a.report),
                      "body": morphology.DEFAULT_LEGS.tolist(), "terrain": "flat",
                      "episodes_per_generation": (2 * a.pairs + 1) * a.rollouts,
                      "es_config": dataclasses.asdict(cfg)},
           "summary": {str(s): v for s, v in summaries.items()},
           "parity": parity_check(summaries),
           "history": {str(s): {side: {k: v for k, v in h.items() if k != "final_theta"}
                                for side, h in per.items()} for s, per in results.items()}}
    write_json_atomic(out / "learn.json", jsonable(doc))
    np.savez(out / "final_theta.npz", **{f"{side}_seed{s}": np.asarray(h["final_theta"], np.float32)
                                         for s, per in results.items() for side, h in per.items()})
    plot(results, out / "learn.png")
    for s, per in summaries.items():
        for side, v in per.items():
            print(f"seed {s} {side:9s}: final mean controller {v['final_mean_controller']:8.2f}, "
                  f"best {v['best_mean_controller']:8.2f}, {v['episodes']} episodes, "
                  f"{v['env_steps']:.3g} env-steps, {v['wall_s']:.0f} s")
    print(f"parity: {doc['parity']}")
    return doc


if __name__ == "__main__":
    main()
