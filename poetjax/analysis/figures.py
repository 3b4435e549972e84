"""The study's figures (paper Figs. 4-7) as matplotlib Figures (Agg canvas, no pyplot state).

Every function takes plain arrays / dicts (computed by ``poetjax.analysis.report``) and returns a
``matplotlib.figure.Figure``; ``save`` writes one to a PNG. Methods are coloured consistently.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from poetjax.analysis import feature_maps

COLORS = {"static": "#1f77b4", "rri": "#ff7f0e", "poet": "#2ca02c"}
LABELS = {"static": "Static", "rri": "RRI", "poet": "POET"}


def new_figure(width: float, height: float, dpi: int = 110) -> Figure:
    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def save(fig: Figure, path) -> None:
    fig.savefig(path, bbox_inches="tight")


def _color(m):
    return COLORS.get(m, "#7f7f7f")


def _label(m):
    return LABELS.get(m, m)


def mean_sd_by_generation(curves):
    """curves: list of (generation (G_i,), value (G_i,)) -> (generations (G,), mean, sd, n) over the
    runs that reached each generation (sd 0 where one run)."""
    gens = np.unique(np.concatenate([np.asarray(g) for g, _ in curves])) if curves else np.zeros(0)
    table = np.full((len(curves), len(gens)), np.nan)
    for i, (g, v) in enumerate(curves):
        table[i, np.searchsorted(gens, g)] = v
    n = np.isfinite(table).sum(0)
    with np.errstate(invalid="ignore"):
        mean = np.nanmean(np.where(n > 0, table, 0.0), 0) if len(curves) else np.zeros(0)
        sd = np.nanstd(table, 0) if len(curves) else np.zeros(0)
    return gens, mean, np.nan_to_num(sd), n


def diversity_over_generations(curves: dict, eval_curves: dict | None = None,
                               window: str = "") -> Figure:
    """Population diversity through evolution (paper Fig. 4 left). Left panel: mean +- sd over runs
    per method on the generation axis; ``curves`` {method: [(generation (G,), diversity (G,)) per
    run]}. Right panel (when ``eval_curves`` {method: [(evaluations (G,), diversity (G,)) per
    run]} is given): every run's curve on the evaluations axis (runs of one method spend different
    evaluations per generation, so no mean), which shows what POET's extra pairs cost. ``window``:
    the matched generation window, for the title."""
    two = bool(eval_curves)
    fig = new_figure(11.0 if two else 6.0, 3.6)
    ax = fig.add_subplot(1, 2 if two else 1, 1)
    for m, cs in curves.items():
        g, mean, sd, _ = mean_sd_by_generation(cs)
        ax.plot(g, mean, color=_color(m), label=f"{_label(m)} (n={len(cs)})")
        ax.fill_between(g, mean - sd, mean + sd, color=_color(m), alpha=0.2, hatch="//",
                        linewidth=0)
    ax.set_xlabel("generation")
    ax.set_ylabel("population diversity (mean L1, px)")
    ax.set_title("Morphological diversity through evolution (POET: the flat pair)"
                 + (f"\n{window}" if window else ""), fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if two:
        ax2 = fig.add_subplot(1, 2, 2, sharey=ax)
        for m, cs in eval_curves.items():
            for i, (e, d) in enumerate(cs):
                ax2.plot(e, d, color=_color(m), alpha=0.7, linewidth=1.0,
                         label=f"{_label(m)} (one line per run)" if i == 0 else None)
        ax2.set_xlabel("evaluations (training + transfers + minimal-criterion checks)")
        ax2.set_title("The same curves against the evaluations spent", fontsize=9)
        ax2.legend(fontsize=8)
        ax2.grid(alpha=0.3)
    return fig


def _bracket(ax, x0, x1, y, h, text):
    ax.plot([x0, x0, x1, x1], [y, y + h, y + h, y], color="k", linewidth=0.8)
    ax.text((x0 + x1) / 2, y + h, text, ha="center", va="bottom", fontsize=7)


def boxplots_with_stars(data: dict, comparisons: dict, title: str, ylabel: str,
                        xlabel: str = "", width: float | None = None) -> Figure:
    """Grouped box plots with the paper's significance brackets (Figs. 4 right, 6, 7).

    data {group: {method: samples}}; comparisons {group: [stats.Comparison]} (brackets show each
    comparison's stars of the Bonferroni-corrected p, 'ns' when not significant)."""
    groups = list(data)
    methods = []
    for g in groups:
        for m in data[g]:
            if m not in methods:
                methods.append(m)
    nm = max(1, len(methods))
    fig = new_figure(width or max(3.5, 1.0 + 1.3 * len(groups) * nm / 3.0 + 1.0), 3.8)
    ax = fig.add_subplot(1, 1, 1)
    step = 0.8 / nm
    all_vals = [np.asarray(v, float) for g in groups for v in data[g].values()]
    finite = np.concatenate([v[np.isfinite(v)] for v in all_vals]) if all_vals else np.zeros(0)
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    span = max(hi - lo, 1e-6)
    for gi, g in enumerate(groups):
        pos = {}
        tops = {}
        for mi, m in enumerate(methods):
            if m not in data[g]:
                continue
            v = np.asarray(data[g][m], float)
            v = v[np.isfinite(v)]
            x = gi + (mi - (nm - 1) / 2) * step
            pos[m] = x
            tops[m] = float(v.max()) if v.size else lo
            if v.size:
                bp = ax.boxplot([v], positions=[x], widths=step * 0.8, patch_artist=True,
                                showfliers=True, flierprops={"markersize": 2})
                for patch in bp["boxes"]:
                    patch.set_facecolor(_color(m))
                    patch.set_alpha(0.6)
                for med in bp["medians"]:
                    med.set_color("k")
                jitter = (np.random.default_rng(gi * 31 + mi).uniform(-1, 1, v.size)
                          * step * 0.25)
                ax.scatter(x + jitter, v, s=6, color=_color(m), edgecolors="k",
                           linewidths=0.3, zorder=3)
        level = 0
        for c in comparisons.get(g, []):
            if c.a not in pos or c.b not in pos:
                continue
            y = max(tops[c.a], tops[c.b], *[tops[m] for m in pos]) + span * (0.06 + 0.12 * level)
            _bracket(ax, pos[c.a], pos[c.b], y, span * 0.03, c.stars)
            level += 1
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels([str(g) for g in groups])
    ax.set_xlim(-0.6, len(groups) - 0.4)
    ax.set_ylim(lo - 0.05 * span, hi + span * (0.15 + 0.12 * 3))
    handles = [ax.plot([], [], "s", color=_color(m), alpha=0.6, label=_label(m))[0]
               for m in methods]
    ax.legend(handles=handles, fontsize=8, loc="best")
    ax.set_ylabel(ylabel)
    if xlabel:
        ax.set_xlabel(xlabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    return fig


def feature_map_figure(maps: dict) -> Figure:
    """Morphological feature maps and QD grids (paper Fig. 5), one row per method.

    maps {method: (label, legs (N, 8), fitness (N,), generation (N,), QDGrid)}: left, every body of
    the run at (total length, total width) coloured by the generation it appeared in; right, the QD
    grid (best fitness per cell, empty cells blank)."""
    n = max(1, len(maps))
    fig = new_figure(10.0, 3.2 * n)
    lr, wr = feature_maps.LENGTH_RANGE, feature_maps.WIDTH_RANGE
    for r, (m, (label, legs, fit, gen, grid)) in enumerate(maps.items()):
        ax = fig.add_subplot(n, 2, 2 * r + 1)
        length, width = feature_maps.features(legs)
        order = np.argsort(gen, kind="stable")
        size = float(np.clip(3000.0 / max(len(gen), 1), 2.0, 16.0))
        sc = ax.scatter(length[order], width[order], c=gen[order], s=size, cmap="viridis",
                        rasterized=True, linewidths=0)
        fig.colorbar(sc, ax=ax, label="generation")
        ax.set_xlim(*lr)
        ax.set_ylim(*wr)
        ax.set_ylabel("total leg width (px)")
        ax.set_title(f"{label}: morphologies ({len(gen)})", fontsize=9)
        ax2 = fig.add_subplot(n, 2, 2 * r + 2)
        im = ax2.imshow(grid.best.T, origin="lower", aspect="auto", cmap="viridis",
                        extent=(grid.length_edges[0], grid.length_edges[-1], grid.width_edges[0],
                                grid.width_edges[-1]), interpolation="nearest")
        fig.colorbar(im, ax=ax2, label="best fitness")
        ax2.set_title(f"{label}: QD grid {grid.best.shape[0]}x{grid.best.shape[1]} "
                      f"(coverage {grid.coverage:.0%})", fontsize=9)
        if r == n - 1:
            ax.set_xlabel("total leg length (px)")
            ax2.set_xlabel("total leg length (px)")
    fig.tight_layout()
    return fig


def strip_every(generations: int, every: int = 40, min_frames: int = 4, max_frames: int = 8) -> int:
    """The strip's interval: ``every`` (the paper's 40) when the run is long enough to give
    ``min_frames`` frames, else an interval giving about ``max_frames`` frames."""
    if generations >= every * min_frames:
        return every
    return max(1, math.ceil(generations / max_frames))


def image_rows(images: list, labels: list) -> Figure:
    """Stack RGBA images (H, W, 4) as rows, each titled by its label (for morphology strips)."""
    n = max(1, len(images))
    fig = new_figure(12.0, 2.4 * n)
    for i, (img, lab) in enumerate(zip(images, labels)):
        ax = fig.add_subplot(n, 1, i + 1)
        ax.imshow(img)
        ax.set_axis_off()
        ax.set_title(lab, fontsize=10, loc="left")
    fig.tight_layout()
    return fig


def to_image(fig: Figure) -> np.ndarray:
    """The RGBA pixels (H, W, 4) uint8 of a rendered figure."""
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba()).copy()
