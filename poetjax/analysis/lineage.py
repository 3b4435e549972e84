"""POET's environment lineage as a picture: which environment came from which, when each was
admitted, removed and first solved, with a thumbnail of each terrain (from ``lineage.json``).

``tree_order(envs)`` lays the tree out depth first (children by admission generation), one row per
environment; ``figure(lineage)`` draws one row per environment: on the left a thumbnail of its
terrain (``terrain.generate`` with a fixed key: one draw of the environment's parameters), on the
right its life as a bar from the generation it was admitted to the one it was removed (or the end
of the run), a link from its parent's bar at its admission, and a star where it was first solved.
"""

from __future__ import annotations

import jax
import numpy as np

from poetjax import render, terrain
from poetjax.analysis.figures import new_figure

MAX_ROWS = 40  # environments drawn at most (the earliest admitted); the rest are counted


def tree_order(envs: list[dict]) -> list[int]:
    """Environment ids in depth-first order from the roots (no parent), children sorted by
    (admitted generation, id); an environment whose parent is unknown counts as a root."""
    ids = {e["env_id"] for e in envs}
    kids: dict = {}
    for e in sorted(envs, key=lambda e: (e["admitted"], e["env_id"])):
        parent = e["parent_id"] if e["parent_id"] in ids else None
        kids.setdefault(parent, []).append(e["env_id"])
    order, stack = [], list(reversed(kids.get(None, [])))
    while stack:
        i = stack.pop()
        order.append(i)
        stack.extend(reversed(kids.get(i, [])))
    return order


def _params(env: dict) -> terrain.EnvParams:
    return terrain.make(**{k: env.get(k) for k in ("roughness", "pit_gap", "stump_height",
                                                   "stair_height", "stair_steps")}, check=False)


def _describe(env: dict) -> str:
    parts = []
    for k, short in (("roughness", "r"), ("pit_gap", "pit"), ("stump_height", "stump"),
                     ("stair_height", "stair")):
        v = env.get(k)
        if v is not None:
            parts.append(f"{short} {v:.1f}" if np.ndim(v) == 0 else
                         f"{short} {v[0]:.1f}-{v[1]:.1f}")
    if env.get("stair_steps") is not None:
        parts.append(f"x{env['stair_steps']}")
    return ", ".join(parts) or "flat"


def figure(lineage: dict, title: str = "", max_rows: int = MAX_ROWS):
    """The lineage picture of one POET run (``lineage.json``'s dict). Returns the Figure."""
    envs = {e["env_id"]: e for e in lineage["environments"]}
    order = tree_order(list(envs.values()))
    hidden = max(len(order) - max_rows, 0)
    if hidden:
        keep = set(sorted(envs, key=lambda i: (envs[i]["admitted"], i))[:max_rows])
        order = [i for i in order if i in keep]
    n = max(len(order), 1)
    end = int(lineage["generation"])
    fig = new_figure(10.0, 0.75 + 0.5 * n)
    gs = fig.add_gridspec(n, 2, width_ratios=(1.0, 3.2), hspace=0.08, wspace=0.02,
                          left=0.02, right=0.98, top=1.0 - 0.45 / (0.75 + 0.5 * n),
                          bottom=0.35 / (0.75 + 0.5 * n))
    tree = fig.add_subplot(gs[:, 1])
    generate = jax.jit(terrain.generate)
    key = jax.random.PRNGKey(0)
    row = {i: r for r, i in enumerate(order)}
    active = set(lineage.get("active_env_ids", []))
    for r, i in enumerate(order):
        e = envs[i]
        ax = fig.add_subplot(gs[r, 0])
        tr = jax.device_get(generate(key, _params(e["env"])))
        render.plot_terrain(np.asarray(tr.x), np.asarray(tr.y), ax=ax, start=False)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.text(0.01, 0.95, f"env {i}: {_describe(e['env'])}", transform=ax.transAxes, va="top",
                fontsize=6, bbox=dict(facecolor="white", alpha=0.7, lw=0, pad=1))
        stop = e["removed"] if e["removed"] is not None else end
        colour = "#2ca02c" if i in active else "#999999"
        tree.plot([e["admitted"], stop], [r, r], color=colour, lw=5, solid_capstyle="butt")
        tree.plot([e["admitted"]], [r], "o", color="k", ms=4)
        if e["removed"] is not None:
            tree.plot([e["removed"]], [r], "x", color="#d62728", ms=7, mew=2)
        if e["solved"] is not None:
            tree.plot([e["solved"]], [r], "*", color="#ffbf00", ms=12, mec="k", mew=0.6)
        p = e["parent_id"]
        if p in row:
            tree.annotate("", xy=(e["admitted"], r), xytext=(e["admitted"], row[p]),
                          arrowprops=dict(arrowstyle="->", color="#1f77b4", lw=1.2))
        score = e.get("admission_score")
        label = (f"{'root' if p is None else f'from env {p}'}, admitted g{e['admitted']}"
                 + (f" (score {score:.0f})" if score is not None and p is not None else "")
                 + (f", solved g{e['solved']}" if e["solved"] is not None else "")
                 + (f", removed g{e['removed']}" if e["removed"] is not None else ""))
        tree.text(max(e["admitted"], 0) + 0.01 * max(end, 1), r - 0.3, label, fontsize=6,
                  va="bottom")
    tree.set_ylim(n - 0.5, -0.5)
    tree.set_xlim(-0.02 * max(end, 1), end * 1.02 + 1)
    tree.set_yticks([])
    tree.set_xlabel("generation", fontsize=8)
    tree.tick_params(labelsize=7)
    tree.grid(axis="x", alpha=0.3)
    head = (f"{title + ': ' if title else ''}environment lineage, {len(envs)} admitted, ANNECS "
            f"{lineage.get('annecs', 0)}\nbar: active (green) / removed (grey); o admitted, "
            f"* first solved, x removed; arrow: parent -> child")
    if hidden:
        head += f"; {hidden} later environments not drawn"
    fig.suptitle(head, fontsize=8)
    return fig
