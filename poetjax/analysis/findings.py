"""The paper's findings checked against a study's comparisons, and report.md's text.

``findings(cmp)`` turns the statistics of ``poetjax.analysis.report`` (Mann-Whitney U with
Bonferroni correction per panel, ``stats``) into one verdict per finding of the paper (§4, §5):
"holds", "reversed", "not significant", "does not hold" or "not measured"; ``markdown`` writes
report.md around them.
"""

from __future__ import annotations

import numpy as np

from poetjax.analysis import figures, matching, stats, suites


def _absent(a, b, present) -> str:
    """Why a comparison of ``a`` and ``b`` is missing: the methods with no run in the report."""
    gone = [figures.LABELS.get(m, m) for m in (a, b) if present is not None and m not in present]
    if not gone:
        return f"no comparison of {figures.LABELS.get(a, a)} and {figures.LABELS.get(b, b)}"
    return f"no {' and no '.join(gone)} runs in this report"


def _greater(name, comps, a, b, what, paper, missing=None, present=None):
    if missing is not None:
        return {"finding": name, "paper": paper, "measured": f"not measured ({missing})",
                "verdict": "not measured"}
    try:
        verdict, c = stats.greater(comps, a, b)
    except KeyError:
        return {"finding": name, "paper": paper,
                "measured": f"not measured ({_absent(a, b, present)})", "verdict": "not measured"}
    la, lb = figures.LABELS.get(a, a), figures.LABELS.get(b, b)
    sw = (c.a, c.b) != (a, b)
    u = c.n_a * c.n_b - c.u if sw else c.u
    med_a, med_b = (c.median_b, c.median_a) if sw else (c.median_a, c.median_b)
    measured = (f"{what}: median {la} {med_a:.3g} vs {lb} {med_b:.3g}; U={u:.1f}, p={c.p:.3g}, "
                f"Bonferroni p={c.p_adj:.3g} ({c.stars}), n={c.n_b if sw else c.n_a},"
                f"{c.n_a if sw else c.n_b}")
    return {"finding": name, "paper": paper, "measured": measured, "verdict": verdict}


def _claim_similar(name, comps, what, paper, missing=None):
    if missing is not None or not comps:
        return {"finding": name, "paper": paper,
                "measured": "not measured" + (f" ({missing})" if missing else ""),
                "verdict": "not measured"}
    sig = [c for c in comps if np.isfinite(c.p_adj) and c.p_adj < stats.ALPHA]
    parts = "; ".join(f"{figures.LABELS.get(c.a, c.a)} vs {figures.LABELS.get(c.b, c.b)} "
                      f"U={c.u:.1f}, p_bonf={c.p_adj:.3g} ({c.stars})" for c in comps)
    verdict = "holds" if not sig else "does not hold"
    return {"finding": name, "paper": paper, "measured": f"{what}: {parts}", "verdict": verdict}


def findings(cmp: dict, suites_missing: str | None = None,
             window: tuple[int, int] | None = None, present=None) -> list[dict]:
    """The paper's findings (§4, §5) checked against this study's comparisons ``cmp``;
    ``suites_missing``: why the suites were not measured (their findings say so), or None;
    ``window``: (end, first late generation) of the matched window, named in the texts;
    ``present``: the methods with runs in the report (a finding not measured names the absent)."""
    def _claim_greater(*a, **kw):
        return _greater(*a, present=present, **kw)

    d, dm = cmp["final_diversity"]["final"], cmp["mean_diversity"]["mean"]
    g, lo = cmp["generalisation"], cmp["local_generalisation"]
    sm = suites_missing
    if window is None:
        final_w, mean_w, late_w = ("final population diversity",
                                   "diversity averaged over generations",
                                   "feature-map coverage of the last quarter of the run")
    else:
        final_w = f"population diversity at generation {window[0]}"
        mean_w = f"diversity averaged over generations 1-{window[0]}"
        late_w = f"feature-map coverage of generations {window[1]}-{window[0]}"
    qd, late = cmp["qd_good_cells"]["good cells"], cmp["late_coverage"]["late coverage"]
    last = max(lo) if lo else 8
    out = [
        _claim_greater("POET final diversity > Static", d, "poet", "static",
                       final_w, "Fig. 4 right, p < 0.01"),
        _claim_greater("POET final diversity > RRI", d, "poet", "rri",
                       final_w, "Fig. 4 right, p < 0.01"),
        _claim_greater("POET diversity > Static throughout the run", dm, "poet", "static",
                       mean_w, "Fig. 4 left"),
        _claim_greater("POET diversity > RRI throughout the run", dm, "poet", "rri",
                       mean_w, "Fig. 4 left"),
        _claim_greater("RRI final diversity < Static", d, "static", "rri",
                       final_w, "§5: RRI had decreased diversity"),
        _claim_greater("POET > RRI in flat unseen environments", g.get("flat", []), "poet", "rri",
                       "scores in the flat category", "Fig. 6, p < 0.0001", sm),
        _claim_greater("Static > RRI in flat unseen environments", g.get("flat", []), "static",
                       "rri", "scores in the flat category", "Fig. 6, p < 0.0001", sm),
        _claim_similar("All three similar in simple unseen environments", g.get("simple", []),
                       "scores in the simple category", "Fig. 6: no significant difference", sm),
        _claim_greater("RRI > POET in the hardest (three features) environments",
                       g.get("three", []), "rri", "poet", "scores in the three-feature category",
                       "Fig. 6, p < 0.0001", sm),
        _claim_greater("RRI > Static in the hardest (three features) environments",
                       g.get("three", []), "rri", "static",
                       "scores in the three-feature category", "Fig. 6, p < 0.0001", sm),
        _claim_greater("POET > RRI in its own (original) environments", lo.get(0, []), "poet",
                       "rri", "local scores, 0 mutations", "Fig. 7, p < 0.05", sm),
        _claim_greater("POET > RRI after 1 mutation of its environments", lo.get(1, []), "poet",
                       "rri", "local scores, 1 mutation", "Fig. 7, p < 0.05", sm),
        _claim_greater(f"RRI > POET after {last} mutations of their environments",
                       lo.get(last, []), "rri", "poet", f"local scores, {last} mutations",
                       "Fig. 7, p < 0.05", sm),
        _claim_greater("POET finds good controllers for more morphologies than Static", qd,
                       "poet", "static", "fraction of QD cells with a good body",
                       "Fig. 5 / §5 (visual)"),
        _claim_greater("POET finds good controllers for more morphologies than RRI", qd, "poet",
                       "rri", "fraction of QD cells with a good body", "Fig. 5 / §5 (visual)"),
        _claim_greater("POET converges morphologically more slowly than Static", late, "poet",
                       "static", late_w,
                       "Fig. 5 / §5 (visual)"),
        _claim_greater("POET converges morphologically more slowly than RRI", late, "poet",
                       "rri", late_w,
                       "Fig. 5 / §5 (visual)"),
    ]
    return out


def _few_runs(groups) -> str:
    """What the number of runs per method allows the per-run measures: the smallest p they can give
    (the two smallest groups, Bonferroni over the pairs of methods of a panel) against 0.05."""
    n = sorted(len(rs) for rs in groups.values())
    if len(n) < 2:
        return "With one method there is no comparison."
    pairs = len(n) * (len(n) - 1) // 2
    p = stats.smallest_p(n[0], n[1])
    p_adj = float(stats.bonferroni([p], pairs)[0])
    text = (f"With {n[0]} runs against {n[1]} the smallest two-sided p of a per-run measure is "
            f"{p:.3g}, {p_adj:.3g} after Bonferroni over {pairs} pair{'s' * (pairs > 1)}")
    if p_adj >= stats.ALPHA:
        return (text + ": the per-run measures cannot be significant, whatever the runs; the "
                "pooled suite scores can, but then describe these few populations rather than "
                "the methods.")
    return text + "."


def markdown(results, runs, groups, cfg, figure_names) -> str:
    """report.md: the runs, the matched window, the findings table, ``figure_names`` (in order),
    the walker clips, POET's lineage pictures and the settings (``results``: results.json's dict
    with ``findings``; ``groups``: ``rundirs.by_method``; ``cfg``: the ``ReportConfig``)."""
    fake = any(r.fake_eval for r in runs)
    win = results["window"]
    lines = ["# Study report", ""]
    lines.append(f"Created {results['created']} from {len(runs)} run directories ("
                 + ", ".join(f"{figures.LABELS.get(m, m)}: {len(rs)}" for m, rs in groups.items())
                 + f"; presets {sorted({r.preset for r in runs})}).")
    if fake:
        lines += ["", "**These runs used the stand-in FAKE evaluation (`--evaluation stand-in`, "
                  "`poetjax.stand_in`): the numbers test the pipeline, not the paper.**"]
    lines += ["", "Statistics: two-sided Mann-Whitney U per pair of methods, Bonferroni-corrected "
              "over the pairs of a panel; **** p < 0.0001, *** < 0.001, ** < 0.01, * < 0.05, ns. "
              "A directional finding holds when the corrected p < 0.05 and the first method ranks "
              "higher. Samples: one per run for diversity and feature-map measures; one per (run, "
              "environment) for the suites. " + _few_runs(groups), ""]
    lines += [f"**Matched generation window: {win['text']}.** Every per-generation measure uses "
              f"it: the diversity curves end at generation {win['end']}; \"throughout the run\" "
              f"is the mean diversity over generations 1-{win['end']}; late coverage covers "
              f"generations {matching.late_start(win['end'], cfg.late_fraction)}-{win['end']} "
              f"(the last {cfg.late_fraction:.0%}); the feature maps hold the bodies of "
              f"generations 0-{win['end']}; final diversity is that of generation {win['end']}.",
              ""]
    if not win["equal_length"]:
        lines += ["**WARNING: the runs are of unequal length "
                  + "(" + ", ".join(f"`{r['path']}`: {r['generations']}" for r in results["runs"])
                  + " generations), so the populations compared at the end of the window are not "
                  "every run's final ones; the generalisation suites, which score final "
                  "populations, were not measured.**", ""]
    evals = {m: sorted({int(r["evaluations_at_window_end"]) for r in results["runs"]
                        if r["method"] == m}) for m in groups}
    if len({b for v in evals.values() for b in v}) > 1:
        lines += ["At generation " + str(win["end"]) + " the methods had spent different numbers "
                  "of evaluations ("
                  + ", ".join(f"{figures.LABELS.get(m, m)}: {'/'.join(map(str, v))}"
                              for m, v in evals.items())
                  + "): the populations compared have the same age, and POET paid for its extra "
                  "pairs (transfers, minimal-criterion checks, their training); the diversity "
                  "figure's right panel shows the curves against the evaluations.", ""]
    done = results.get("scoring") or []
    if done:
        stored = sum(rec["source"] == "stored" for rec in done)
        lines += [f"Suite scores: {len(done)} (run, suite) sets, {len(done) - stored} scored by "
                  f"this report in {sum(rec['seconds'] for rec in done if rec['source'] != 'stored'):.0f} s"
                  + (f", {stored} loaded from `scores/` (scored before for the same program, "
                     "input and machine)" if stored else "") + ".", ""]
    switched = [(r, r["tracked_switch"]) for r in results["runs"] if r["tracked_switch"]]
    for r, sw in switched:
        inside = sw["generation"] <= win["end"]
        lines += [f"**Tracked pair of `{r['path']}`: from generation {sw['generation']} on it is "
                  f"environment {sw['env_id']}, not the root (flat) pair**, which was evicted as "
                  f"the oldest pair past max_pairs; the curves and measures follow the oldest "
                  f"active pair" + ("" if inside else f" (after the window's end, generation "
                                                      f"{win['end']})") + ".", ""]
    lines += ["## Findings of the paper", "", "| # | finding (paper) | measured here | verdict |",
              "|---|---|---|---|"]
    for i, f in enumerate(results["findings"], 1):
        lines.append(f"| {i} | {f['finding']} ({f['paper']}) | {f['measured']} | "
                     f"**{f['verdict']}** |")
    lines += ["", "## Figures", ""]
    for name in figure_names:
        lines.append(f"![{name}]({name})")
    if results.get("clips"):
        lines += ["", "## The best walkers", "",
                  "The best walker (highest stored fitness) of each population of each method's "
                  "first run, rolled out on the real physics in its own environment"
                  + (" (these runs were trained with the FAKE evaluation, so the walkers are "
                     "not expected to walk)" if fake else "") + ":", ""]
        for c in results["clips"]:
            lines.append(f"**{figures.LABELS.get(c['method'], c['method'])}** "
                         f"(`{c['run']}`; " + "; ".join(
                             f"{s['label']}: return {s['return']:.1f}" for s in c["segments"])
                         + f")\n\n![{c['file']}]({c['file']})\n")
    if results.get("lineage"):
        lines += ["", "## POET environment lineage", "",
                  "Every environment a POET run admitted, from the tree of parents (depth first), "
                  "with one terrain drawn from its parameters; the bar is its life in the run.",
                  ""]
        for p in results["lineage"]:
            lines.append(f"`{p['run']}`: {p['environments']} environments, ANNECS {p['annecs']}"
                         f"\n\n![{p['file']}]({p['file']})\n")
    poet_runs = [r for r in results["runs"] if r.get("environments")]
    if poet_runs:
        lines += ["", "## POET's environments", "",
                  "Per POET run over its generations (metrics.jsonl's creation records): "
                  "creation steps, child environments created (mutations of the pairs eligible "
                  "to reproduce), those passing the minimal criterion, those admitted beyond the "
                  "root, those removed, and the run's ANNECS at its end.", "",
                  "| run | creation steps | created | passed MC | admitted beyond root | "
                  "removed | ANNECS |", "|---|---|---|---|---|---|---|"]
        for r in poet_runs:
            e = r["environments"]
            lines.append(f"| `{r['path']}` | {e['creation_steps']} | {e['created']} | "
                         f"{e['passed_mc']} | {e['admitted_beyond_root']} | {e['removed']} | "
                         f"{e['annecs']} |")
    lines += ["", "## Runs", "", "| run | method | seed | preset | generations | evaluations | "
              f"evaluations at generation {win['end']} | tracked pair |",
              "|---|---|---|---|---|---|---|---|"]
    for r in results["runs"]:
        sw = r["tracked_switch"]
        tracked = ("root throughout" if not sw else
                   f"root until {sw['generation'] - 1}, then environment {sw['env_id']}")
        lines.append(f"| `{r['path']}` | {r['method']} | {r['seed']} | {r['preset']} | "
                     f"{r['generations']} | {r['evaluations']} | "
                     f"{r['evaluations_at_window_end']} | {tracked} |")
    lines += ["", "## Settings", "",
              f"- global suite: {cfg.suite.per_category} environments x {len(suites.CATEGORIES)} "
              f"categories {suites.CATEGORIES}, seed {cfg.suite.seed}, thresholds roughness "
              f"{suites.THRESHOLDS[0]}, pit gap {suites.THRESHOLDS[1]}, stump height "
              f"{suites.THRESHOLDS[2]} (upper bounds), above-threshold values up to "
              f"{cfg.suite.above_factor} x threshold",
              f"- local suites: {cfg.local_per_class} environments per class, mutations "
              f"{tuple(cfg.local_counts)}, offsets roughness {suites.LOCAL_OFFSETS[0]}, others "
              f"{suites.LOCAL_OFFSETS[1]}",
              f"- QD grid {cfg.grid_bins} x {cfg.grid_bins}; good cell: best fitness >= worst + "
              f"{cfg.quality_fraction} x (best - worst) filled cell of any run = "
              f"{results['qd_quality_threshold']:.4g}",
              f"- late coverage: the last {cfg.late_fraction:.0%} of the matched window "
              f"(generations {matching.late_start(win['end'], cfg.late_fraction)}-{win['end']})",
              ""]
    return "\n".join(lines) + "\n"
