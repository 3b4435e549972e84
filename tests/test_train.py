"""``poetjax.train``: the one call from Python makes the run the command line makes (the same
keys, config, validation and run directory), on the real physics (smoke preset, 2 generations)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import poetjax
from runhelpers import records

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_train_returns_and_writes_what_the_command_line_writes(tmp_path):
    seen = []
    state, recs = poetjax.train("static", preset="smoke", seed=0, overrides={"generations": 2},
                                progress_fn=lambda g, r: seen.append(g))
    assert [r["generation"] for r in recs] == [1, 2] == seen and int(state.generation) == 2
    out = poetjax.train("static", preset="smoke", seed=0, out=tmp_path / "py",
                        overrides={"generations": 2})
    assert out.run_dir == tmp_path / "py" and out.config["run"]["max_steps"] == 100
    cli = tmp_path / "cli"
    subprocess.run([sys.executable, "-m", "experiments.static", "--preset", "smoke", "--seed", "0",
                    "--generations", "2", "--out", str(cli)], cwd=ROOT, check=True,
                   env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True)
    strip = [{k: v for k, v in r.items() if k != "step_seconds"} for r in recs]
    assert records(tmp_path / "py") == records(cli) == strip
    assert json.loads((tmp_path / "py" / "config.json").read_text()) == json.loads(
        (cli / "config.json").read_text())


def test_train_refuses_bad_settings_before_any_work(tmp_path):
    with pytest.raises(SystemExit, match=r"overrides\['ga.popsize'\] is invalid: unknown field"):
        poetjax.train("static", overrides={"ga.popsize": 12})
    with pytest.raises(SystemExit, match="--generations = -3 is invalid: must be an integer >= 0"):
        poetjax.train("static", overrides={"generations": -3})
    with pytest.raises(SystemExit, match="preset = 'tiny' is invalid"):
        poetjax.train("static", preset="tiny")
    with pytest.raises(ValueError, match="method = 'nsga' is invalid"):
        poetjax.train("nsga")
    with pytest.raises(TypeError, match="unknown option"):
        poetjax.train("static", generation=2)
    assert not any(tmp_path.iterdir())
