"""The README is a manual: short, naming no commit, its links and tests existing, and each headline
figure the one in the committed JSON it comes from (the documents in docs/ keep the logs)."""

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
DOCS = sorted((ROOT / "docs").glob("*.md"))


def _json(path):
    return json.loads((ROOT / path).read_text())


def test_readme_is_short_and_names_no_commit():
    assert len(README.splitlines()) <= 250
    hashes = [w for w in re.findall(r"\b[0-9a-f]{7,40}\b", README)
              if re.search(r"\d", w) and re.search(r"[a-f]", w)]
    assert not hashes, hashes
    for phrase in ("this round", "the run before", "in the run before", "round before"):
        assert phrase not in README.lower(), phrase


@pytest.mark.parametrize("path", [ROOT / "README.md", *DOCS], ids=lambda p: p.name)
def test_links_resolve_inside_the_repository(path):
    text = path.read_text()
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+://", target) or target.startswith("#"):
            continue
        assert (path.parent / target.split("#")[0]).exists(), f"{path.name}: {target}"


def test_every_test_the_guarantees_name_exists():
    named = []
    for row in [line for line in README.splitlines() if line.startswith("| **")]:
        current = None
        for file, name in re.findall(r"(tests/[\w/]+\.py)?::(\w+)", row):
            current = file or current
            named.append((current, name))
        named += [(f, None) for f in re.findall(r"`(tests/[\w/]+\.py)`", row)]
    assert len(named) > 10
    for file, name in named:
        source = (ROOT / file).read_text()
        assert name is None or f"def {name}(" in source, (file, name)


def test_headline_figures_are_the_committed_ones():
    walker = _json("docs/learning/walker.json")
    parity = _json("docs/parity/parity.json")["random"]["flat"]
    learn = _json("docs/learning/es_c638/learn.json")["parity"]["median_final_mean_controller"]
    bench = _json("docs/bench.json")
    assert f"**{walker['mean_return']:.1f}**" in README
    assert f"{walker['box2d']['mean_return']:.1f} in" in README
    assert f"**{100 * parity['poetjax']['fall_rate']:.1f} %**" in README
    assert f"**{100 * parity['gymnasium']['fall_rate']:.1f} %**" in README
    assert f"×{parity['median_length_ratio']:.2f} apart" in README
    assert f"**{learn['poetjax']:.1f}** in poetjax against **{learn['gymnasium']:.1f}**" in README
    assert f"**{bench['ratio_vs_gymnasium_machine']:.2f}×**" in README
    assert f"takes {bench['ga_seconds_per_generation']:.1f} s" in README
    assert f"{bench['ga_seconds_per_generation']:.1f} s per GA generation" in README


STUDY = ROOT / "docs/study_cpu/results.json"


def study_row(i: int, f: dict) -> str:
    """README's row of the study's finding ``f`` (results.json): the measurement without its
    name, which the finding's own text gives."""
    measured = f["measured"].split(": ", 1)[-1]
    return f"| {i} | {f['finding']} | {f['paper']} | {measured} | **{f['verdict']}** |"


def poet_environments(results: dict) -> str:
    """README's sentence of POET's environments per seed (results.json's runs)."""
    envs = [r["environments"] for r in sorted(results["runs"], key=lambda r: r["seed"])
            if r["method"] == "poet"]
    return "; ".join(f"{what} {' / '.join(str(e[k]) for e in envs)}" for what, k in
                     (("environments created", "created"),
                      ("admitted beyond the root", "admitted_beyond_root"), ("ANNECS", "annecs")))


def test_the_study_table_is_the_committed_reports():
    if not STUDY.exists():  # no findings table without the report it comes from
        assert "## What the study shows" not in README
        return
    results = json.loads(STUDY.read_text())
    assert len(results["findings"]) == 17
    for i, f in enumerate(results["findings"], 1):
        assert study_row(i, f) in README, f["finding"]
    assert poet_environments(results) in README
