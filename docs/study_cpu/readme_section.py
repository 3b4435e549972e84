"""README's "What the study shows" from docs/study_cpu/results.json, once the report is written:
``python docs/study_cpu/readme_section.py`` (the rows as tests/test_readme.py checks them; run again
after a new report). It replaces the section if present and points the study bullet at it."""

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))
from test_readme import poet_environments, study_row  # noqa: E402

res = json.loads((ROOT / 'docs/study_cpu/results.json').read_text())
table = ["| # | the paper's finding | paper | here: medians, U, p, Bonferroni p, n | verdict |",
         "|---|---|---|---|---|"] + [study_row(i, f) for i, f in enumerate(res["findings"], 1)]
study = json.loads((ROOT / 'docs/study_cpu/runs/study.json').read_text())["runs"]
hours = {m: " / ".join(f"{study[f'{m}-seed{s}']['seconds'] / 3600:.2f}" for s in range(3))
         for m in ("static", "rri", "poet")}
sec = f"""## What the study shows

Static, RRI and POET, seeds 0–2, 200 generations each at the cpu preset, scored in the paper's
suites ([docs/study_cpu/report.md](docs/study_cpu/report.md), its figures and `results.json`; the
runs, resumable, in `docs/study_cpu/runs`). The populations move forward and none walks to POET's
criterion of 200: the best fresh score at most 114.1 / 186.1 / 141.2 (Static, flat), 103.9 / 149.8
/ 162.0 (RRI, in its generation's environment), 160.5 / 128.9 / 86.9 (POET's flat pair). So no POET
pair was ever eligible to reproduce, and over 9 creation steps a seed:
{poet_environments(res)}. At this preset POET is one flat pair, a Static run that also spends
evaluations on transfers (84 288 against 76 800), and its findings compare it as that.

""" + "\n".join(table) + f"""

Three runs a side: a per-run measure (rows 1–5, 14–17) can give no p below 0.1 (0.3 after
Bonferroni), so it cannot be significant; the suite rows pool 10 environments × 3 runs a side and
describe these 9 populations more than the methods. Wall time per seed (`runs/study.json`, 2 cores,
some with pauses or other work beside them): Static {hours['static']} h, RRI {hours['rri']} h,
POET {hours['poet']} h; the suites ≈ 35–45 min a run. The paper's 10 seeds × 1000 generations need a GPU.

![final diversity](docs/study_cpu/final_diversity.png) ![generalisation](docs/study_cpu/generalisation.png)

"""
p = ROOT / "README.md"
t = p.read_text()
if "## What the study shows" in t:
    t = t[:t.index("## What the study shows")] + t[t.index("## Guarantees"):]
i = t.index("## Guarantees")
t = t[:i] + sec + t[i:]
i, j = t.index("- **The study runs end to end.**"), t.index("- **It is fast enough to try.**")
t = t[:i] + """- **The study runs end to end.** `experiments.study` + `experiments.report` reproduce the paper's
  §4 figures and check each of its findings (Mann-Whitney U, Bonferroni); the study at the cpu
  preset: [What the study shows](#what-the-study-shows). [docs/study.md](docs/study.md)
""" + t[j:]
p.write_text(t)
print(f"README.md: {len(t.splitlines())} lines")
