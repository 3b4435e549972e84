"""Every input is validated with a named error (field, value, allowed range): runner flags, the
config.json a resumed run loads, leg arrays and environment parameters at the public entry points.
All checks run before any work, so these tests compile nothing but one tiny fake run."""

from __future__ import annotations

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax.run import train
from poetjax import evaluate, morphology, policy, terrain

FAKE = ["--preset", "smoke", "--evaluation", "stand-in"]


# --------------------------------------------------------------------------------------------------
# Command-line flags
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("flags, message", [
    (["--budget", "-5"], "--budget = -5 is invalid: must be an int in [1, 2000000000]"),
    (["--budget", "0"], "--budget = 0 is invalid: must be an int in [1, 2000000000]"),
    (["--generations", "-1"], "--generations = -1 is invalid: must be an integer >= 0"),
    (["--checkpoint-every", "0"], "--checkpoint-every = 0 is invalid: must be an int >= 1"),
    (["--keep", "0"], "--keep = 0 is invalid: must be an int >= 1"),
    (["--max-steps", "0"], "--max-steps = 0 is invalid: must be an int in [1, 10000]"),
    (["--seed", "-1"], "--seed = -1 is invalid: must be an int in [0, 9223372036854775807]"),
    (["--step-delay", "-1"], "--step-delay = -1.0 is invalid: must be a finite number"),
    (["--step-delay", "nan"], "--step-delay = nan is invalid"),
])
def test_bad_flag_values_are_named(tmp_path, flags, message):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        train.main("poet", FAKE + ["--out", str(out)] + flags)
    assert message in str(e.value)
    assert not out.exists()  # refused before anything was written


@pytest.mark.parametrize("flags, message", [
    (["--preset", "fast"], "argument --preset: invalid choice: 'fast' (choose from"),
    (["--budget", "lots"], "argument --budget: invalid int value: 'lots'"),
    (["--generations", "1.5"], "argument --generations: invalid int value: '1.5'"),
    (["--optimizer", "adam"], "argument --optimizer: invalid choice: 'adam'"),
])
def test_bad_flag_types_and_choices_are_named(tmp_path, capsys, flags, message):
    with pytest.raises(SystemExit) as e:
        train.main("poet", FAKE + ["--out", str(tmp_path / "run")] + flags)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_bad_run_directories_are_named(tmp_path):
    missing = tmp_path / "missing"
    with pytest.raises(SystemExit, match=r"--resume = '.*missing' is invalid: must be an existing "
                                         r"run directory \(it does not exist\)"):
        train.main("poet", ["--resume", str(missing)])
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SystemExit, match="--resume = .* is invalid: must be a run directory"):
        train.main("poet", ["--resume", str(f)])
    with pytest.raises(SystemExit, match="--out = .* is invalid: must be a directory"):
        train.main("poet", FAKE + ["--out", str(f)])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SystemExit, match="is not a run directory: config.json not found"):
        train.main("poet", ["--resume", str(empty)])
    with pytest.raises(SystemExit, match="--out = .* is invalid: must be omitted with --resume"):
        train.main("poet", ["--resume", str(empty), "--out", str(tmp_path / "elsewhere")])


# --------------------------------------------------------------------------------------------------
# config.json of a resumed run
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("validation") / "run"
    train.main("poet", FAKE + ["--generations", "0", "--out", str(run)])
    return run


def _tampered(base_run, tmp_path, edit):
    run = tmp_path / "run"
    shutil.copytree(base_run, run)
    conf = json.loads((run / "config.json").read_text())
    edit(conf)
    (run / "config.json").write_text(json.dumps(conf))
    return run


def _set(path, value):
    def edit(conf):
        d = conf
        *parents, last = path.split(".")
        for k in parents:
            d = d[k]
        if value is KeyError:
            del d[last]
        else:
            d[last] = value
    return edit


@pytest.mark.parametrize("path, value, message", [
    # unknown fields
    ("config.ga.popsize", 8, "unknown config field(s) ['popsize']"),
    ("run.colour", "red", "unknown field run.colour (known fields:"),
    ("options.speed", 2, "unknown field options.speed (known fields:"),
    # wrong types
    ("config.ga.pop_size", "8", "GAConfig.pop_size = '8' is invalid: must be an even int >= 2"),
    ("config.mc_low", "low", "POETConfig.mc_low = 'low' is invalid: must be a finite number"),
    ("run.fake_eval", "yes", "run.fake_eval = 'yes' is invalid: must be a bool"),
    ("options.keep", "3", "options.keep = '3' is invalid: must be an int >= 1"),
    # out of range / misspelt
    ("config.ga.pop_size", 0, "GAConfig.pop_size = 0 is invalid: must be an even int >= 2"),
    ("config.budget", -1, "POETConfig.budget = -1 is invalid: must be None (no cap) or an int in "
     "[1, 2000000000]"),
    ("config.ga.crowding", "determinstic", "GAConfig.crowding = 'determinstic' is invalid: must be "
                                           "one of ('deterministic', 'rtr')"),
    ("run.seed", -3, "run.seed = -3 is invalid: must be an int in [0, "),
    ("run.preset", "huge", "run.preset = 'huge' is invalid: must be one of ('paper', 'cpu', "
                           "'quick', 'smoke')"),
    ("run.max_steps", KeyError, "missing field run.max_steps (an int in [1, 10000])"),
    ("options.checkpoint_every", 0, "options.checkpoint_every = 0 is invalid: must be an int >= 1"),
    ("options.generations", -2, "options.generations = -2 is invalid: must be null or an integer "
                                ">= 0"),
    ("options.generations", None, "options.generations = None is invalid: must be an integer >= 0 "
                                  "(config.budget is None: the generations are the run's only"),
    ("run.limit", "budget", "run.limit = 'budget' is invalid: must be one of ('generations', "
                            "'generations or budget')"),
    ("run.limit", "generations or budget", "run.limit = 'generations or budget' is invalid: must "
                                           "be 'generations' (config.budget is None)"),
    ("run.limit", KeyError, "missing field run.limit (one of ('generations', 'generations or "
                            "budget')); a run directory written before runs were limited by "
                            "generations"),
    ("format_version", 99, "format_version 99 is not supported"),
    ("method", "evolve", "method = 'evolve' is invalid: must be one of"),
])
def test_bad_config_json_is_named(base_run, tmp_path, path, value, message):
    run = _tampered(base_run, tmp_path, _set(path, value))
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    with pytest.raises(SystemExit) as e:
        train.main("poet", ["--resume", str(run)])
    assert message in str(e.value)
    assert "config.json" in str(e.value)
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before  # untouched


def test_edited_or_foreign_config_json_is_refused(base_run, tmp_path):
    # a valid but edited config no longer matches the fingerprint of its checkpoints
    run = _tampered(base_run, tmp_path, _set("run.seed", 5))
    with pytest.raises(SystemExit, match=r"no usable checkpoint(.|\n)*different run config"):
        train.main("poet", ["--resume", str(run)])
    # another method's run
    with pytest.raises(SystemExit, match="method: saved 'poet', requested 'rri'"):
        train.main("rri", ["--resume", str(base_run)])
    (run / "config.json").write_text('{"format_version": 1, "method": "po')  # truncated
    with pytest.raises(SystemExit, match="unreadable or corrupted"):
        train.main("poet", ["--resume", str(run)])


# --------------------------------------------------------------------------------------------------
# Leg arrays and environment parameters where they enter (concrete inputs of the public API)
# --------------------------------------------------------------------------------------------------

P = 2
W = np.zeros((P, policy.NUM_WEIGHTS), np.float32)
LEGS = np.stack([morphology.DEFAULT_LEGS] * P)
KEY = jax.random.PRNGKey(0)


def test_leg_sizes_outside_reference_bounds_are_named():
    legs = LEGS.copy()
    legs[1, 3] = 70.0
    with pytest.raises(ValueError, match=r"legs\[1, 3\] \(l_low_h\) = 70 is outside the allowed "
                                         r"range \[8.5, 59.5\] px"):
        evaluate.evaluate(KEY, W, legs, terrain.flat())
    legs[1, 3] = 34.0
    legs[0, 0] = 1.0
    with pytest.raises(ValueError, match=r"legs\[0, 0\] \(l_up_w\) = 1 is outside .*\[2, 14\]"):
        evaluate.episodes(KEY, W, legs, terrain.flat())
    with pytest.raises(ValueError, match=r"legs: shape \(2, 7\) is invalid"):
        evaluate.episodes(KEY, W, LEGS[:, :7], terrain.flat())
    with pytest.raises(ValueError, match="legs: contains non-finite values"):
        evaluate.rollout(KEY, W[0], np.full(8, np.nan, np.float32), terrain.flat())


@pytest.mark.parametrize("kwargs, message", [
    (dict(roughness=11.0), "roughness = 11 is outside the allowed range [0.0, 10.0]"),
    (dict(pit_gap=(0.05, 1.0)), "pit_gap[0] = 0.05 is outside the allowed range [0.1, 10.0]"),
    (dict(stump_height=(1.0, 6.0)), "stump_height[1] = 6 is outside the allowed range [0.4, 5.0]"),
    (dict(stair_height=(1.0, 2.0), stair_steps=12), "stair_steps = 12 is outside the allowed "
                                                    "range [2, 9]"),
    (dict(pit_gap=(3.0, 2.0)), "pit_gap: lower bound 3 exceeds upper bound 2"),
])
def test_environment_parameters_outside_mutation_bounds_are_named(kwargs, message):
    with pytest.raises(ValueError) as e:
        terrain.make(**kwargs)
    assert message in str(e.value)
    with pytest.raises(ValueError) as e:  # and at the evaluation entry point
        evaluate.evaluate(KEY, W, LEGS, terrain.make(**kwargs, check=False))
    assert message in str(e.value)


def test_other_evaluation_inputs_are_named():
    w = W.copy()
    w[1, 7] = np.nan
    with pytest.raises(ValueError, match=r"weights\[1, 7\] = nan is invalid: must be finite"):
        evaluate.evaluate(KEY, w, LEGS, terrain.flat())
    with pytest.raises(ValueError, match=r"weights: shape \(2, 10\) is invalid: must be \(P, 2720\)"):
        evaluate.evaluate(KEY, W[:, :10], LEGS, terrain.flat())
    with pytest.raises(ValueError, match="rollouts = 0 is invalid: must be an int >= 1"):
        evaluate.evaluate(KEY, W, LEGS, terrain.flat(), rollouts=0)
    with pytest.raises(ValueError, match="env_params: batched .* must be one unbatched"):
        evaluate.evaluate(KEY, W, LEGS, terrain.stack([terrain.flat(), terrain.flat()]))
    with pytest.raises(ValueError, match="env_params: dict is invalid: must be a terrain.EnvParams"):
        evaluate.evaluate(KEY, W, LEGS, {"roughness": 0.0})


def test_traced_inputs_are_not_checked():
    """Inside jit the values are unknown: no check (and no error) happens at trace time."""
    seen = []
    flat = terrain.flat()

    def f(legs):
        evaluate.check_inputs(jnp.asarray(W), legs, flat)
        seen.append(True)
        return legs.sum()

    jax.jit(f).lower(jnp.full((P, 8), 1000.0)).compile()  # would be out of bounds if concrete
    assert seen
