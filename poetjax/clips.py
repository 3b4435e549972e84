"""Clips of evolved walkers: the best individual of each population rolled out in its own
environment on the real physics and written as one GIF (or MP4 when ffmpeg is present).

``populations(final)`` turns a run's final arrays (``final_population.npz``, or ``final_arrays`` of
a live state) into one ``Population`` per (population, environment): Static one, RRI one per each of
its five environments, POET one per active pair. ``best(pop, k)`` picks the k fittest individuals;
``record`` rolls one out (``render.rollout_frames``); ``write`` animates several rollouts one after
another into one file, each segment at least ``MIN_FRAMES`` frames: an episode that ends early
holds its last frame (the state is frozen once done), and a short horizon is padded with it.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from poetjax import render, terrain, walker

MIN_FRAMES = 40  # frames per segment at least (0.8 s at 50 FPS), so a short episode is watchable
MAX_SEGMENT_FRAMES = 250  # frames per segment at most: long horizons are subsampled (``every``)


class Population(NamedTuple):
    """One population in one environment: weights (P, W), legs (P, 8) px, fitness (P,), env (one
    EnvParams), label (e.g. ``"pair 2 (env 5)"``)."""

    weights: np.ndarray
    legs: np.ndarray
    fitness: np.ndarray
    env: terrain.EnvParams
    label: str


def _params(features) -> terrain.EnvParams:
    from poetjax.analysis import suites  # EnvParams from feature vectors (8,)

    return suites.params_from_features(np.asarray(features, np.float32))


def populations(final: dict, method: str) -> list[Population]:
    """Every (population, environment) of a run's final arrays (``final_arrays`` / the npz)."""
    w, legs, fit = (np.asarray(final[k]) for k in ("weights", "legs", "fitness"))
    feats = np.asarray(final["env_features"], np.float32).reshape(-1, 8)
    if w.ndim == 3:  # POET: one population per active pair
        ids = np.asarray(final["env_id"]).reshape(-1)
        return [Population(w[i], legs[i], fit[i], _params(feats[i]),
                           f"pair {i} (env {int(ids[i])})") for i in range(w.shape[0])]
    if len(feats) == 1:
        return [Population(w, legs, fit, _params(feats[0]), "population (flat)")]
    from poetjax.curricula import RRI_ENV_NAMES  # RRI: one population, its five environments

    return [Population(w, legs, fit, _params(f),
                       f"env {j} ({RRI_ENV_NAMES[j] if j < len(RRI_ENV_NAMES) else j})")
            for j, f in enumerate(feats)]


def best(pop: Population, k: int = 1) -> list[int]:
    """Indices of the ``k`` fittest individuals (NaN last), best first."""
    f = np.where(np.isfinite(pop.fitness), pop.fitness, -np.inf)
    return [int(i) for i in np.argsort(-f, kind="stable")[:max(int(k), 1)]]


def record(key, pop: Population, index: int, steps: int, max_steps: int) -> render.Rollout:
    """Roll out individual ``index`` of ``pop`` for ``steps`` env steps (horizon ``max_steps``)."""
    return render.rollout_frames(key, pop.weights[index], pop.legs[index], pop.env, steps,
                                 max_steps)


def frame_indices(n_states: int, every: int, min_frames: int = MIN_FRAMES) -> list[int]:
    """The states drawn for one segment: every ``every``-th, then the last one held until there
    are ``min_frames``."""
    idx = list(range(0, n_states, max(int(every), 1)))
    return idx + [idx[-1]] * max(min_frames - len(idx), 0)


def default_every(steps: int) -> int:
    """2 (25 frames a second, as ``render.write_gif``), more for long horizons so that one segment
    stays within ``MAX_SEGMENT_FRAMES`` frames."""
    return max(2, -(-(int(steps) + 1) // MAX_SEGMENT_FRAMES))


def mp4_available() -> bool:
    """Whether matplotlib can write MP4 here (an ffmpeg binary, or imageio-ffmpeg's)."""
    from matplotlib import animation, rcParams

    if animation.FFMpegWriter.isAvailable():
        return True
    try:
        import imageio_ffmpeg
    except ImportError:
        return False
    rcParams["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
    return animation.FFMpegWriter.isAvailable()


def output_path(path) -> tuple[Path, str]:
    """(the file actually written, a note or ""): ``.mp4`` becomes ``.gif`` without ffmpeg."""
    path = Path(path)
    if path.suffix.lower() == ".mp4" and not mp4_available():
        return path.with_suffix(".gif"), ("no ffmpeg here (install ffmpeg or imageio-ffmpeg for "
                                          "MP4): wrote a GIF instead")
    if path.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"--out = {str(path)!r} is invalid: must end in .gif or .mp4")
    return path, ""


def write(segments, path, every: int = 2, size=(6.0, 3.0), dpi: int = 80,
          min_frames: int = MIN_FRAMES) -> int:
    """Animate ``segments`` (``[(Rollout, label)]``) one after another into ``path`` (.gif with
    Pillow, .mp4 with ffmpeg); the camera follows the hull. Returns the number of frames written
    (per segment ``len(frame_indices(...))``). Every frame carries a frame counter, so held frames
    stay distinct (GIF writers merge identical frames)."""
    from matplotlib.animation import FFMpegWriter, PillowWriter

    path = Path(path)
    fps = max(1, round(walker.FPS / max(int(every), 1)))
    writer = (FFMpegWriter(fps=fps) if path.suffix.lower() == ".mp4" else PillowWriter(fps=fps))
    plan = [(ro, label, frame_indices(len(ro.q), every, min_frames)) for ro, label in segments]
    total = sum(len(p[2]) for p in plan)
    fig = render.new_figure(*size, dpi=dpi)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    n = 0
    with writer.saving(fig, str(path), dpi):
        for ro, label, idx in plan:
            ground = np.interp(ro.q[:, 0], ro.tx, ro.ty)
            for i in idx:
                ax.clear()
                x = ro.q[i, 0]
                render.draw(ax, ro.q[i], ro.legs, (ro.tx, ro.ty), view=(x - 3.0, x + 7.0),
                            ylim=(ground[i] - 1.5, ground[i] + 3.5))
                ax.text(0.01, 0.97, f"{label}\nt = {i}  return {ro.ret[i]:.1f}"
                        f"{'  (done)' if ro.done[i] else ''}", transform=ax.transAxes, va="top",
                        fontsize=8)
                ax.text(0.99, 0.03, f"{n + 1}/{total}", transform=ax.transAxes, ha="right",
                        fontsize=6, color="0.3")
                ax.set_xticks([])
                ax.set_yticks([])
                writer.grab_frame()
                n += 1
    return n


def best_walkers_clip(final: dict, method: str, path, max_steps: int, *, pair: int | None = None,
                      k: int = 1, steps: int | None = None, every: int | None = None,
                      seed: int = 0, title: str = "", limit: int | None = None) -> dict:
    """The clip of a run's final arrays: the ``k`` best walkers of each (or the ``pair``-th; or the
    first ``limit``) population in its own environment, written to ``path`` (see
    ``output_path``). Returns
    ``{"path", "frames", "segments": [{"label", "rank", "index", "fitness", "return"}], "note"}``
    (``rank`` 1 is a population's best, the GIF's "#1"; ``index`` its individual)."""
    pops = populations(final, method)
    if pair is not None:
        if not 0 <= int(pair) < len(pops):
            raise ValueError(f"--pair = {pair} is invalid: must be an int in [0, {len(pops) - 1}] "
                             f"(this run has {len(pops)} population/environment(s): "
                             + ", ".join(p.label for p in pops) + ")")
        pops = [pops[int(pair)]]
    if limit is not None:
        pops = pops[:max(int(limit), 1)]
    steps = int(max_steps if steps is None else steps)
    every = default_every(steps) if every is None else int(every)
    out, note = output_path(path)
    key = jax.random.PRNGKey(int(seed))
    segments, info = [], []
    for pop in pops:
        for rank, i in enumerate(best(pop, k)):
            ro = record(key, pop, i, steps, max_steps)
            label = f"{title + ': ' if title else ''}{pop.label}, #{rank + 1} (individual {i}, " \
                    f"fitness {float(pop.fitness[i]):.1f})"
            segments.append((ro, label))
            info.append({"label": pop.label, "rank": rank + 1, "index": i,
                         "fitness": float(pop.fitness[i]), "return": float(ro.ret[-1])})
    out.parent.mkdir(parents=True, exist_ok=True)
    frames = write(segments, out, every)
    return {"path": str(out), "frames": frames, "segments": info, "note": note}
