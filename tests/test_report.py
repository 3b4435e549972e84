"""experiments.study + experiments.report end to end on tiny fake-evaluation runs."""

import json

import numpy as np

from poetjax.analysis import report, rundirs

PNG = b"\x89PNG\r\n\x1a\n"


def test_study_then_report_end_to_end(tmp_path):
    from experiments import report as report_cli
    from experiments import study

    out = tmp_path / "study"
    args = ["--seeds", "1", "--methods", "static,poet", "--preset", "smoke", "--generations", "3",
            "--out", str(out), "--fake-eval"]
    dirs = study.main(args)
    assert [d.name for d in dirs] == ["static-seed0", "poet-seed0"]
    assert all(study.status(d) == "finished" for d in dirs)
    log = json.loads((out / "study.json").read_text())
    assert set(log["runs"]) == {"static-seed0", "poet-seed0"}
    assert all(r["seconds"] > 0 and r["generations"] == 3 for r in log["runs"].values())
    # a second call skips finished runs; a longer cap resumes them
    mtime = (dirs[0] / "metrics.jsonl").stat().st_mtime
    study.main(args)
    assert (dirs[0] / "metrics.jsonl").stat().st_mtime == mtime
    assert study.status(out / "rri-seed0") == "missing"

    rep = tmp_path / "report"
    res = report_cli.main([str(out), "--out", str(rep), "--per-category", "3",
                           "--local-per-class", "2", "--grid", "8"])
    for name in report.FIGURES:
        data = (rep / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 2000, name
    md = (rep / "report.md").read_text()
    names = [f["finding"] for f in res["findings"]]
    assert len(names) == 17
    for f in res["findings"]:
        assert f["finding"] in md
        assert f["verdict"] in ("holds", "reversed", "not significant", "does not hold",
                                "not measured")
    assert "FAKE evaluation" in md
    # RRI is absent: its findings are "not measured"; with one run each nothing is significant
    verdicts = {f["finding"]: f["verdict"] for f in res["findings"]}
    assert verdicts["POET final diversity > RRI"] == "not measured"
    assert verdicts["POET final diversity > Static"] == "not significant"
    results = json.loads((rep / "results.json").read_text())
    assert set(results["generalisation"]) == {"flat", "simple", "one", "two", "three"}
    assert len(results["generalisation"]["two"]["poet"]) == 3
    assert set(results["local_generalisation"]) == {"0", "1", "2", "4", "8"}
    assert len(results["local_generalisation"]["8"]["static"]) == 2
    # final diversity is the tracked (flat-pair) population's, as logged in metrics.jsonl
    for d in dirs:
        run = rundirs.load(d)
        m = run.metrics[-1]["diversity"]
        got = results["final_diversity"][run.method][0]
        np.testing.assert_allclose(got, m, rtol=1e-4)
    assert results["strips"]["poet"]["generations"][0] == 0
    # the environment lineage of the POET run and one walker clip per method, embedded
    from PIL import Image

    assert [p["file"] for p in results["lineage"]] == ["lineage_poet-seed0.png"]
    assert (rep / "lineage_poet-seed0.png").read_bytes().startswith(PNG)
    assert "## POET environment lineage" in md and "![lineage_poet-seed0.png]" in md
    assert [c["file"] for c in results["clips"]] == ["walker_static.gif", "walker_poet.gif"]
    for c in results["clips"]:
        assert f"![{c['file']}]({c['file']})" in md
        with Image.open(rep / c["file"]) as im:
            assert im.n_frames == c["frames"] >= 40 * len(c["segments"]) >= 40
