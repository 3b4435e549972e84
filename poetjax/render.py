"""Headless pictures of the walker and its terrain (matplotlib, Agg; no display needed).

Figures are built as ``matplotlib.figure.Figure`` with an Agg canvas, so nothing here touches
pyplot's global state or backend (safe in scripts, tests and notebooks alike; in a notebook a
returned figure shows inline with ``display(fig)``).

Geometry (see ``poetjax.walker``): x forward, z up, metres. q (7,) = [x, z, hull angle, hip_l,
knee_l, hip_r, knee_r]; angles are counter-clockwise positive. The hips sit at
(0, ``walker.HIP_ANCHOR_Z``) in the hull frame; a thigh's world angle is hull +
``walker.HIP_REFERENCE`` + hip, a shin's that plus knee; a segment of world angle a hangs from
its top joint along (sin a, -cos a) and is drawn as a w x h rectangle (legs (8,) in pixels, ``SCALE`` px per metre).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from poetjax import env, morphology, policy, terrain, walker
from poetjax.morphology import SCALE

SEGMENTS = ("thigh_l", "shin_l", "thigh_r", "shin_r")  # order of ``leg_corners``
# Colours of the original BipedalWalker (gym): sky, grass, hull, left / right legs.
SKY = (0.9, 0.9, 1.0)
GROUND = (0.4, 0.6, 0.3)
GROUND_EDGE = (0.25, 0.4, 0.2)
HULL_FACE, HULL_EDGE = (0.5, 0.4, 0.9), (0.3, 0.3, 0.5)
LEG_FACE = {"l": (0.7, 0.4, 0.6), "r": (0.5, 0.2, 0.4)}
LEG_EDGE = {"l": (0.5, 0.3, 0.5), "r": (0.3, 0.1, 0.3)}


def new_figure(width: float = 8.0, height: float = 4.0, dpi: int = 100) -> Figure:
    """A pyplot-free Figure with an Agg canvas (``width`` x ``height`` inches)."""
    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


# ------------------------------------------------------------------------------------------------
# Geometry (numpy)
# ------------------------------------------------------------------------------------------------


def _unpack(state_or_q, legs=None, terrain_xy=None):
    """(q (7,), legs (8,) or None, (tx, ty) or None) from a WalkerState or a q array."""
    if hasattr(state_or_q, "phys"):
        st = state_or_q
        q = st.phys.q
        legs = st.legs if legs is None else legs
        terrain_xy = (st.tx, st.ty) if terrain_xy is None else terrain_xy
    else:
        q = state_or_q
    q = np.asarray(q, np.float64)
    if q.shape != (walker.NQ,):
        raise ValueError(f"q: expected shape ({walker.NQ},), got {q.shape}")
    legs = None if legs is None else np.asarray(legs, np.float64)
    if legs is not None and legs.shape != (morphology.NUM_LEG_PARAMS,):
        raise ValueError(f"legs: expected shape (8,), got {legs.shape}")
    if terrain_xy is not None:
        terrain_xy = (np.asarray(terrain_xy[0], np.float64), np.asarray(terrain_xy[1], np.float64))
    return q, legs, terrain_xy


def hull_vertices(q) -> np.ndarray:
    """World (x, z) vertices (5, 2) of the hull polygon for q (7,)."""
    q = np.asarray(q, np.float64)
    c, s = np.cos(q[2]), np.sin(q[2])
    return q[:2] + walker.HULL_POLY.astype(np.float64) @ np.array([[c, -s], [s, c]]).T


def joint_positions(q, legs) -> dict:
    """World (x, z) positions (2,) of 'hip', 'knee_l', 'foot_l', 'knee_r', 'foot_r' and the world
    angles of the four segments ('thigh_l', ... in radians) for q (7,), legs (8,) px."""
    q = np.asarray(q, np.float64)
    legs = np.asarray(legs, np.float64)
    h = legs[1::2] / SCALE  # thigh_l, shin_l, thigh_r, shin_r lengths, metres
    th = q[2]
    hip = q[:2] + np.array([-np.sin(th), np.cos(th)]) * walker.HIP_ANCHOR_Z
    out = {"hip": hip}
    refs = walker.HIP_REFERENCE
    for side, j, k, ref in (("l", 3, 4, refs[0]), ("r", 5, 6, refs[1])):
        a_up = th + ref + q[j]
        a_low = a_up + q[k]
        i = 0 if side == "l" else 2
        knee = hip + h[i] * np.array([np.sin(a_up), -np.cos(a_up)])
        foot = knee + h[i + 1] * np.array([np.sin(a_low), -np.cos(a_low)])
        out.update({f"knee_{side}": knee, f"foot_{side}": foot,
                    f"thigh_{side}": a_up, f"shin_{side}": a_low})
    return out


def leg_corners(q, legs) -> np.ndarray:
    """Corners (4, 4, 2) of the four leg rectangles (order ``SEGMENTS``) in world (x, z).

    Per segment: top-left, top-right, bottom-right, bottom-left relative to the segment axis; the
    top edge (width w) is centred on the segment's top joint, the sides have length h.
    """
    legs = np.asarray(legs, np.float64)
    j = joint_positions(q, legs)
    tops = (j["hip"], j["knee_l"], j["hip"], j["knee_r"])
    out = np.zeros((4, 4, 2))
    for n, (name, top) in enumerate(zip(SEGMENTS, tops)):
        w, h = legs[2 * n] / SCALE, legs[2 * n + 1] / SCALE
        a = j[name]
        down = np.array([np.sin(a), -np.cos(a)])  # along the segment
        across = np.array([np.cos(a), np.sin(a)])  # perpendicular (down rotated by +90 deg)
        half = 0.5 * w * across
        out[n] = [top - half, top + half, top + half + h * down, top - half + h * down]
    return out


def standing_q(legs, x: float = 0.0, ground: float = 0.0) -> np.ndarray:
    """q (7,) of a body standing upright on flat ``ground`` at hull x: joint angles 0, the lowest
    corner touching (the start pose of ``env.reset`` without its clearance: skin + 1 cm)."""
    depth = float(walker.leg_depth(np.asarray(legs, np.float32)))
    return np.array([x, ground + depth, 0.0, 0.0, 0.0, 0.0, 0.0])


# ------------------------------------------------------------------------------------------------
# Drawing
# ------------------------------------------------------------------------------------------------


def _terrain_patch(tx, ty, bottom: float, **kw) -> Polygon:
    xy = np.concatenate([np.stack([tx, ty], -1), [[tx[-1], bottom], [tx[0], bottom]]])
    return Polygon(xy, closed=True, **kw)


def _ground_in(tx, ty, x0, x1):
    m = (tx >= x0) & (tx <= x1)
    ys = ty[m] if m.any() else np.interp([x0, x1], tx, ty)
    return float(ys.min()), float(ys.max())


def draw(ax, state_or_q, legs=None, terrain_xy=None, view=None, ylim=None,
         label: str | None = None) -> dict:
    """Draw terrain (filled below its polyline), leg rectangles and hull on ``ax``.

    state_or_q: an ``env.WalkerState`` (its legs / terrain are used unless given) or q (7,);
    legs (8,) px; terrain_xy: (tx (N,), ty (N,)) metres or None (no ground); view: (x0, x1) in
    metres or None = auto around the hull (4 m behind, 8 m ahead); ylim: (z0, z1) or None = fit the
    ground in view and the body. The axes get an equal aspect. Returns the artists by name:
    'terrain' (or None), 'hull', 'thigh_l', 'shin_l', 'thigh_r', 'shin_r' (Polygon patches; each
    patch's gid is its name).
    """
    q, legs, txy = _unpack(state_or_q, legs, terrain_xy)
    if legs is None:
        raise ValueError("draw: legs are required with a bare q")
    hull = hull_vertices(q)
    corners = leg_corners(q, legs)
    x0, x1 = (q[0] - 4.0, q[0] + 8.0) if view is None else (float(view[0]), float(view[1]))
    body = np.concatenate([hull, corners.reshape(-1, 2)])
    lo, hi = float(body[:, 1].min()), float(body[:, 1].max())
    if txy is not None:
        g_lo, g_hi = _ground_in(*txy, x0, x1)
        lo, hi = min(lo, g_lo), max(hi, g_hi)
    z0, z1 = (lo - 1.0, hi + 1.0) if ylim is None else (float(ylim[0]), float(ylim[1]))

    ax.set_facecolor(SKY)
    artists = {"terrain": None}
    if txy is not None:
        tx, ty = txy
        # only the points near the view (plus one on either side)
        i0 = max(int(np.searchsorted(tx, x0 - 1.0)) - 1, 0)
        i1 = min(int(np.searchsorted(tx, x1 + 1.0, side="right")) + 1, tx.size)
        tp = _terrain_patch(tx[i0:i1], ty[i0:i1], min(z0, float(ty.min())) - 10.0,
                            facecolor=GROUND, edgecolor=GROUND_EDGE, linewidth=1.0, zorder=1,
                            gid="terrain")
        ax.add_patch(tp)
        artists["terrain"] = tp
    for n, name in enumerate(SEGMENTS):
        side = name[-1]
        p = Polygon(corners[n], closed=True, facecolor=LEG_FACE[side], edgecolor=LEG_EDGE[side],
                    linewidth=0.8, zorder=2 if side == "l" else 3, gid=name)
        ax.add_patch(p)
        artists[name] = p
    hp = Polygon(hull, closed=True, facecolor=HULL_FACE, edgecolor=HULL_EDGE, linewidth=1.0,
                 zorder=4, gid="hull")
    ax.add_patch(hp)
    artists["hull"] = hp
    ax.set_xlim(x0, x1)
    ax.set_ylim(z0, z1)
    ax.set_aspect("equal", adjustable="box")
    if label:
        ax.set_title(label, fontsize=9)
    return artists


def plot_walker(q, legs, tx=None, ty=None, path=None, view=None, title: str | None = None,
                size=(8.0, 4.0)) -> Figure:
    """One picture of the body legs (8,) px at q (7,) on the terrain (tx, ty (N,) metres; None:
    no ground); saved to ``path`` (PNG etc.) when given. Returns the Figure."""
    fig = new_figure(*size)
    ax = fig.add_subplot(1, 1, 1)
    draw(ax, q, legs, None if tx is None else (tx, ty), view=view, label=title)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path)
    return fig


def plot_terrain(tx, ty, ax=None, title: str | None = None, start: bool = True):
    """The whole terrain polyline tx, ty (N,) metres, filled below (heights exaggerated: the axes
    are not equal); marks the start x and the finish flag when ``start``. Draws on ``ax`` (a new Figure when None); returns the axes."""
    if ax is None:
        ax = new_figure(10.0, 2.5).add_subplot(1, 1, 1)
    tx, ty = np.asarray(tx, np.float64), np.asarray(ty, np.float64)
    lo, hi = float(ty.min()), float(ty.max())
    ax.set_facecolor(SKY)
    ax.add_patch(_terrain_patch(tx, ty, lo - 2.0, facecolor=GROUND, edgecolor=GROUND_EDGE,
                                linewidth=0.8, gid="terrain"))
    if start:
        ax.axvline(terrain.START_X, color="k", lw=0.8, ls=":")
        ax.axvline(terrain.FINISH_X, color="r", lw=0.8, ls="--")
    ax.set_xlim(float(tx[0]), float(tx[-1]))
    ax.set_ylim(lo - 1.0, hi + 2.0)  # no equal aspect: heights are exaggerated
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def morphology_strip(list_of_legs, labels=None, path=None, spacing: float = 3.0,
                     height: float = 3.0) -> Figure:
    """Bodies (a sequence of legs (8,) px) standing side by side on flat ground, ``spacing``
    metres apart, each titled by its label; saved to ``path`` when given. Returns the Figure."""
    legs_list = [np.asarray(l, np.float64) for l in list_of_legs]
    n = len(legs_list)
    if n == 0:
        raise ValueError("morphology_strip: no bodies given")
    labels = [None] * n if labels is None else list(labels)
    if len(labels) != n:
        raise ValueError(f"morphology_strip: {n} bodies but {len(labels)} labels")
    xs = spacing * np.arange(n)
    tops = [hull_vertices(standing_q(legs))[:, 1].max() for legs in legs_list]
    top = max(tops)
    fig = new_figure(max(2.0, height * spacing * n / (top + 1.4)), height)
    ax = fig.add_subplot(1, 1, 1)
    gx = np.array([-spacing, xs[-1] + spacing])
    gy = np.zeros(2)
    for i, (legs, x) in enumerate(zip(legs_list, xs)):
        draw(ax, standing_q(legs, x=float(x)), legs, (gx, gy) if i == 0 else None,
             view=(-spacing / 2, xs[-1] + spacing / 2))
    for x, lab in zip(xs, labels):
        if lab:
            ax.text(x, top + 0.25, lab, ha="center", va="bottom", fontsize=9)
    ax.set_ylim(-0.5, top + 0.9)
    ax.set_yticks([])
    ax.set_xticks([])
    fig.tight_layout()
    if path is not None:
        fig.savefig(path)
    return fig


# ------------------------------------------------------------------------------------------------
# Rollouts
# ------------------------------------------------------------------------------------------------


class Rollout(NamedTuple):
    """One recorded episode: q (T+1, 7) from the reset state on, reward/ret (T+1,) (step reward and
    running return), done (T+1,) bool, tx/ty (N,) the terrain, legs (8,) px, action (T+1, 4) the
    raw action each step applied (zeros for the reset step and once done: those ignore it). After
    the episode ends the state is frozen (env.step returns a done state unchanged), so T+1 =
    steps + 1."""

    q: np.ndarray
    reward: np.ndarray
    ret: np.ndarray
    done: np.ndarray
    tx: np.ndarray
    ty: np.ndarray
    legs: np.ndarray
    action: np.ndarray | None = None


@functools.lru_cache(maxsize=None)
def _jitted(max_steps: int):
    def act_step(state, weights):
        a = policy.apply(weights, state.obs)
        used = state.started & ~state.done  # the reset step and a done state ignore the action
        return env.step(state, a, max_steps), jax.numpy.where(used, a, 0.0)
    # env.init has no physics; the first act_step on its state is the reset step (action ignored),
    # so the physics is compiled once, in act_step
    return jax.jit(env.init), jax.jit(act_step)


def rollout_frames(key, weights, legs, env_params, steps: int = 200,
                   max_steps: int = env.MAX_STEPS) -> Rollout:
    """Run one episode (weights (2720,), legs (8,) px, one EnvParams) for ``steps`` env steps with
    a Python loop over a jitted ``env.step`` and record q after the reset and after every step
    (the same episode as ``env.reset(key, legs, env_params)`` followed by ``env.step``)."""
    init, act_step = _jitted(int(max_steps))
    weights = jax.numpy.asarray(weights, jax.numpy.float32)
    st, a = act_step(init(key, jax.numpy.asarray(legs, jax.numpy.float32), env_params), weights)
    recs = [jax.device_get((st.phys.q, st.reward, st.ret, st.done, a))]
    for _ in range(int(steps)):
        st, a = act_step(st, weights)
        recs.append(jax.device_get((st.phys.q, st.reward, st.ret, st.done, a)))
    q, rew, ret, done, action = (np.stack(x) for x in zip(*recs))
    return Rollout(q=q.astype(np.float64), reward=rew, ret=ret, done=done,
                   tx=np.asarray(st.tx), ty=np.asarray(st.ty), legs=np.asarray(st.legs),
                   action=action)


def frames_figure(ro: Rollout, indices, cols: int = 3, width: float = 4.0) -> Figure:
    """A grid of stills of the rollout ``ro`` at the given frame indices. Returns the Figure."""
    indices = list(indices)
    rows = -(-len(indices) // cols)
    fig = new_figure(width * cols, 0.55 * width * rows)
    for n, i in enumerate(indices):
        ax = fig.add_subplot(rows, cols, n + 1)
        draw(ax, ro.q[i], ro.legs, (ro.tx, ro.ty), label=f"t = {i}, return {ro.ret[i]:.1f}")
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    return fig


def write_gif(ro: Rollout, path, every: int = 2, size=(6.0, 3.0), dpi: int = 80) -> int:
    """Animate a recorded rollout into a GIF at ``path`` (every ``every``-th frame, real-time
    speed); the camera follows the hull. Returns the number of frames written:
    ``len(range(0, len(ro.q), every))``."""
    from matplotlib.animation import PillowWriter

    every = max(int(every), 1)
    idx = range(0, len(ro.q), every)
    fig = new_figure(*size, dpi=dpi)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    # a 10 m x 5 m window that follows the hull, its floor 1.5 m below the ground under the hull
    ground = np.interp(ro.q[:, 0], ro.tx, ro.ty)
    writer = PillowWriter(fps=max(1, round(walker.FPS / every)))
    with writer.saving(fig, str(path), dpi):
        for i in idx:
            ax.clear()
            x = ro.q[i, 0]
            draw(ax, ro.q[i], ro.legs, (ro.tx, ro.ty), view=(x - 3.0, x + 7.0),
                 ylim=(ground[i] - 1.5, ground[i] + 3.5))
            # the step counter makes every frame distinct (GIF writers merge identical frames)
            ax.text(0.01, 0.97, f"t = {i}  return {ro.ret[i]:.1f}{'  (done)' if ro.done[i] else ''}",
                    transform=ax.transAxes, va="top", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
            writer.grab_frame()
    return len(idx)


def rollout_gif(key, weights, legs, env_params, path, steps: int = 200, every: int = 2,
                max_steps: int = env.MAX_STEPS) -> Rollout:
    """Roll out one episode (``rollout_frames``) and write it as a GIF to ``path`` with
    matplotlib's PillowWriter: ``len(range(0, steps + 1, every))`` frames. Returns the Rollout."""
    ro = rollout_frames(key, weights, legs, env_params, steps, max_steps)
    write_gif(ro, path, every)
    return ro
