"""The run programs as a researcher's tool: every config field from the command line
(``--set``, ``--config``), inputs refused before any work, SIGTERM / SIGINT saving a checkpoint that
``--resume`` finishes exactly, and run files readable under the user's umask. Stand-in evaluation
(``--fake-eval``, the older spelling of ``--evaluation stand-in``) and tiny runs only."""

from __future__ import annotations

import json
import os
import signal
import stat
import sys
from pathlib import Path

import pytest

from experiments import runner
from runhelpers import assert_same_files, records, signal_at, subprocess_env

FAKE = ["--preset", "smoke", "--fake-eval"]


def _config(run):
    return json.loads((Path(run) / "config.json").read_text())


# --------------------------------------------------------------------------------------------------
# --set and --config
# --------------------------------------------------------------------------------------------------


def test_set_fields_are_recorded_and_resume_refuses_a_changed_one(tmp_path):
    run = tmp_path / "run"
    runner.main("static", FAKE + ["--set", "ga.pop_size=12", "--set", "max_steps=80",
                                  "--set", "ga.modify_rate=0.1", "--set", "generations=1",
                                  "--out", str(run)])
    c = _config(run)
    assert c["config"]["ga"]["pop_size"] == 12 and c["run"]["max_steps"] == 80
    assert c["config"]["ga"]["modify_rate"] == 0.1 and c["options"]["generations"] == 1
    rec = records(run)
    assert [r["evaluations"] for r in rec] == [24]  # 2 x P = 2 x 12 evaluations per generation
    # the same value is accepted on resume (the saved config is the base), a changed one refused
    runner.main("static", ["--resume", str(run), "--set", "ga.pop_size=12", "--generations", "2"])
    assert [r["generation"] for r in records(run)] == [1, 2]
    with pytest.raises(SystemExit, match=r"config\.ga\.pop_size: saved 12, requested 16"):
        runner.main("static", ["--resume", str(run), "--set", "ga.pop_size=16"])
    with pytest.raises(SystemExit, match=r"run\.max_steps: saved 80, requested 90"):
        runner.main("static", ["--resume", str(run), "--set", "max_steps=90"])


def test_config_file_replays_a_run_and_flags_win(tmp_path):
    first = tmp_path / "first"
    runner.main("poet", FAKE + ["--set", "mc_high=250", "--set", "ga.tournament_size=3",
                                "--generations", "0", "--out", str(first)])
    again = tmp_path / "again"
    runner.main("poet", ["--config", str(first / "config.json"), "--seed", "4", "--out",
                         str(again)])
    a, b = _config(first), _config(again)
    assert b["config"] == a["config"] and b["config"]["mc_high"] == 250.0
    assert b["run"] == dict(a["run"], seed=4) and b["run"]["evaluation"] == "stand-in"
    # a plain settings file, nested and dotted
    f = tmp_path / "settings.json"
    f.write_text(json.dumps({"ga": {"pop_size": 10}, "mc_low": -150, "max_steps": 60,
                             "generations": 0}))
    third = tmp_path / "third"
    runner.main("poet", FAKE + ["--config", str(f), "--set", "ga.pop_size=14", "--out",
                                str(third)])
    c = _config(third)
    assert c["config"]["ga"]["pop_size"] == 14  # --set wins over the file
    assert c["config"]["mc_low"] == -150 and c["run"]["max_steps"] == 60
    with pytest.raises(SystemExit, match="it is a 'poet' run's config, this program runs 'rri'"):
        runner.main("rri", ["--config", str(first / "config.json"), "--out", str(tmp_path / "x")])


@pytest.mark.parametrize("flags, message", [
    (["--set", "ga.popsize=12"], "--set ga.popsize=12 is invalid: unknown field 'ga.popsize'; did "
                                 "you mean ga.pop_size?"),
    (["--set", "mc_hihg=3"], "--set mc_hihg=3 is invalid: unknown field 'mc_hihg'; did you mean "
                             "mc_high"),
    (["--set", "ga.pop_size=0"], "--set ga.pop_size=0: GAConfig.pop_size = 0 is invalid: must be "
                                 "an even int >= 2"),
    (["--set", "ga.pop_size=7"], "--set ga.pop_size=7: GAConfig.pop_size = 7 is invalid"),
    (["--set", "ga.replace_rate=1.5"], "--set ga.replace_rate=1.5: GAConfig.replace_rate = 1.5 is "
                                       "invalid: must be a float in [0, 1]"),
    (["--set", "mc_low=500"], "POETConfig.mc_high = 400.0 is invalid: must be greater than "
                              "mc_low = 500.0"),
    (["--set", "ga.pop_size=twelve"], "--set ga.pop_size=twelve is invalid: must be an int"),
    (["--set", "proposal_transfer=maybe"], "--set proposal_transfer=maybe is invalid: must be "
                                           "true or false"),
    (["--set", "max_steps=0"], "--set max_steps=0: --max-steps = 0 is invalid: must be an int in "
                               "[1, 10000]"),
    (["--set", "generations=-2"], "--set generations=-2: --generations = -2 is invalid"),
    (["--set", "pop_size"], "--set 'pop_size' is invalid: must be FIELD=VALUE"),
    (["--set", "preset=huge"], "--set preset=huge is invalid: it disagrees with --preset smoke"),
    (["--max-steps", "50", "--set", "max_steps=60"], "--set max_steps=60 is invalid: it disagrees "
                                                     "with --max-steps 50"),
    (["--config", "/nonexistent/c.json"], "--config /nonexistent/c.json is invalid: the file does "
                                          "not exist"),
    # inputs accepted nowhere before: a budget below one generation, a horizon above the maximum
    (["--budget", "3"], "--budget = 3 is invalid: must be an int >= 16, the evaluations of one "
                        "generation (2 x ga.pop_size = 16)"),
    (["--set", "budget=20", "--set", "ga.pop_size=12"], "--set budget=20: --budget = 20 is "
                                                        "invalid: must be an int >= 24"),
    (["--optimizer", "es", "--budget", "16"], "--budget = 16 is invalid: must be an int >= 17, the "
                                              "evaluations of one generation (2 x "
                                              "es.antithetic_pairs + 1 = 17)"),
    (["--max-steps", "10000000"], "--max-steps = 10000000 is invalid: must be an int in "
                                  "[1, 10000]"),
    (["--render-every", "0"], "--render-every = 0 is invalid: must be an int >= 1"),
])
def test_bad_settings_are_refused_naming_them(tmp_path, flags, message):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        runner.main("poet", FAKE + ["--out", str(out)] + flags)
    assert message in str(e.value)
    assert not out.exists()  # refused before anything was written


def test_bad_config_file_is_refused(tmp_path):
    f = tmp_path / "c.json"
    for text, message in (("[1, 2]", "must hold a JSON object of settings"),
                          ("{not json", "not readable JSON"),
                          ('{"ga": {"pop_size": "8"}}', "GAConfig.pop_size = '8' is invalid"),
                          ('{"ga": {"colour": 1}}', "unknown field 'ga.colour'")):
        f.write_text(text)
        with pytest.raises(SystemExit) as e:
            runner.main("static", FAKE + ["--config", str(f), "--out", str(tmp_path / "run")])
        assert message in str(e.value) and "--config" in str(e.value)
        assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------------------------------
# The evaluation (--evaluation, recorded as run.evaluation; run.fake_eval before it)
# --------------------------------------------------------------------------------------------------


def test_evaluation_is_recorded_and_a_resume_must_match_it(tmp_path):
    run = tmp_path / "run"
    runner.main("static", ["--preset", "smoke", "--evaluation", "stand-in", "--generations", "1",
                           "--out", str(run)])
    assert _config(run)["run"]["evaluation"] == "stand-in" and "fake_eval" not in _config(run)["run"]
    with pytest.raises(SystemExit, match=r"run\.evaluation: saved 'stand-in', requested 'physics'"):
        runner.main("static", ["--resume", str(run), "--evaluation", "physics"])
    with pytest.raises(SystemExit, match=r"--fake-eval = True is invalid: must be omitted with "
                                         r"--evaluation physics"):
        runner.main("static", FAKE + ["--evaluation", "physics", "--out", str(tmp_path / "x")])
    runner.main("static", ["--resume", str(run), "--fake-eval", "--generations", "2"])
    assert [r["generation"] for r in records(run)] == [1, 2]


def test_a_run_directory_with_run_fake_eval_resumes_as_it_was_written(tmp_path, monkeypatch):
    """A config.json written before run.evaluation records ``run.fake_eval`` (and its checkpoints
    carry that config's fingerprint): it resumes with its own fields, bit-identical to a run
    made in one go, and refuses the physics."""
    from poetjax.analysis import rundirs
    from poetjax.run import resume

    def legacy(method, args, base_cfg=None, _new=resume.run_config):
        config = _new(method, args, base_cfg)
        run = {k: v for k, v in config["run"].items() if k != "evaluation"}
        return dict(config, run=dict(run, fake_eval=config["run"]["evaluation"] == "stand-in"))

    old, ref = tmp_path / "old", tmp_path / "ref"
    with monkeypatch.context() as m:
        m.setattr(resume, "run_config", legacy)
        runner.main("static", FAKE + ["--generations", "2", "--out", str(old)])
    assert _config(old)["run"]["fake_eval"] is True and "evaluation" not in _config(old)["run"]
    with pytest.raises(SystemExit, match=r"run\.fake_eval: saved True, requested False"):
        runner.main("static", ["--resume", str(old), "--evaluation", "physics"])
    runner.main("static", ["--resume", str(old), "--evaluation", "stand-in", "--generations", "4"])
    runner.main("static", FAKE + ["--generations", "4", "--out", str(ref)])
    assert_same_files(old, ref)
    assert _config(old)["run"]["fake_eval"] is True  # its config (and fingerprint) kept
    assert rundirs.load(old).evaluation == "stand-in" and rundirs.load(old).fake_eval


# --------------------------------------------------------------------------------------------------
# Permissions
# --------------------------------------------------------------------------------------------------


def test_run_files_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        run = tmp_path / "run"
        runner.main("static", FAKE + ["--generations", "2", "--out", str(run)])
    finally:
        os.umask(old)
    for name in ("config.json", "lineage.json", "final_population.npz", "metrics.jsonl",
                 "morphologies.bin"):
        mode = stat.S_IMODE((run / name).stat().st_mode)
        assert mode == 0o644, (name, oct(mode))
    old = os.umask(0o077)  # a private umask is honoured too
    try:
        runner.main("static", ["--resume", str(run), "--generations", "3"])
    finally:
        os.umask(old)
    assert stat.S_IMODE((run / "config.json").stat().st_mode) == 0o600


def test_a_metrics_file_replaced_under_a_running_run_takes_its_next_records(tmp_path):
    """metrics.jsonl is opened per record, as morphologies.bin: replacing it while the run goes on
    (a checkout, or a stash and its pop, rewrite it as a new file) loses no record to the unlinked
    copy an open handle would keep writing to."""
    import poetjax

    run = tmp_path / "run"
    path = run / "metrics.jsonl"

    def replace_it(generation, record):
        if generation == 2:
            copy = run / "metrics.copy"
            copy.write_bytes(path.read_bytes())
            os.replace(copy, path)  # a new inode under the same name

    poetjax.train("static", preset="smoke", seed=0, out=str(run), evaluation="stand-in",
                  overrides={"generations": 4}, progress_fn=replace_it)
    assert [r["generation"] for r in records(run)] == [1, 2, 3, 4]


# --------------------------------------------------------------------------------------------------
# Signals
# --------------------------------------------------------------------------------------------------


def _cmd(*args):
    return [sys.executable, "-m", "experiments.static", *FAKE, "--generations", "9",
            "--checkpoint-every", "3", *args]


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_saves_a_checkpoint_and_resume_finishes_the_same(tmp_path, tmp_path_factory,
                                                                signum):
    env = subprocess_env(tmp_path_factory)
    ref = tmp_path / "ref"
    runner.main("static", _cmd("--out", str(ref))[3:])
    run = tmp_path / "run"
    rc, out = signal_at(_cmd("--out", str(run), "--step-delay", "1.0"), "gen     4/", env, signum)
    assert rc == 128 + signum, out
    name = signal.Signals(signum).name
    assert f"{name} received: checkpoint saved at generation 4; resume with --resume {run}" in out
    # generation 4 is no scheduled checkpoint (every 3): the signal saved it
    assert (run / "checkpoints" / "4").is_dir()
    assert [r["generation"] for r in records(run)] == [1, 2, 3, 4]
    import subprocess

    res = subprocess.run([sys.executable, "-m", "experiments.static", "--resume", str(run)],
                         cwd=runner_root(), env=env, capture_output=True, text=True, timeout=300,
                         check=True)
    assert "resumed" in res.stdout and "at generation 4" in res.stdout
    assert_same_files(run, ref)
    assert records(run)[-1] == records(ref)[-1]  # the same final metrics line
    # and the same final state, every array of the pytree bit for bit
    import chex
    import jax

    from poetjax import checkpoint, curricula, runfiles

    cfg = runfiles.config_from_dict(curricula.StaticConfig, _config(run)["config"])
    template = curricula.Static.init(jax.random.PRNGKey(0), cfg)
    (s_run, g_run), (s_ref, g_ref) = (checkpoint.restore(d, template) for d in (run, ref))
    assert g_run == g_ref == 9
    chex.assert_trees_all_equal(s_run, s_ref)


def runner_root() -> Path:
    return Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------------
# Report flags
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("flag, value, message", [
    ("--grid", "0", "--grid = 0 is invalid: must be an int >= 1 (QD grid cells per axis)"),
    ("--grid", "-3", "--grid = -3 is invalid: must be an int >= 1"),
    ("--per-category", "0", "--per-category = 0 is invalid: must be an int >= 1"),
    ("--local-per-class", "0", "--local-per-class = 0 is invalid: must be an int >= 1"),
    ("--strip-every", "0", "--strip-every = 0 is invalid: must be an int >= 1"),
    ("--env-batch", "0", "--env-batch = 0 is invalid: must be an int >= 1"),
    ("--eval-seed", "-1", "--eval-seed = -1 is invalid: must be an int >= 0"),
    ("--devices", "0", "--devices = 0 is invalid: must be an int >= 1"),
    ("--clip-steps", "-1", "--clip-steps = -1 is invalid: must be an int >= 0"),
    ("--clip-populations", "0", "--clip-populations = 0 is invalid: must be an int >= 1"),
])
def test_bad_report_flags_are_refused_before_any_work(tmp_path, flag, value, message):
    from experiments import report

    with pytest.raises(SystemExit) as e:
        report.main([str(tmp_path / "missing"), "--out", str(tmp_path / "rep"), flag, value])
    assert message in str(e.value)
    assert not (tmp_path / "rep").exists()


def test_report_refuses_missing_and_unfinished_runs(tmp_path):
    from experiments import report

    with pytest.raises(SystemExit, match="no such run directory"):
        report.main([str(tmp_path / "missing"), "--out", str(tmp_path / "rep")])
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    with pytest.raises(SystemExit, match="no final_population.npz"):
        report.main([str(run), "--out", str(tmp_path / "rep")])
    assert not (tmp_path / "rep").exists()


def test_study_passes_set_to_every_run_and_resumes_with_it(tmp_path):
    from experiments import study

    def args(pop):
        return ["--seeds", "1", "--methods", "static,poet", "--preset", "smoke", "--fake-eval",
                "--generations", "1", "--set", f"ga.pop_size={pop}", "--out", str(tmp_path)]

    dirs = study.main(args(10))
    assert [_config(d)["config"]["ga"]["pop_size"] for d in dirs] == [10, 10]
    (dirs[1] / "final_population.npz").unlink()  # the POET run becomes unfinished: resumed
    with pytest.raises(SystemExit, match=r"config\.ga\.pop_size: saved 10, requested 12"):
        study.main(args(12))
    study.main(args(10))  # resumed with the same --set: accepted, and finished again
    assert (dirs[1] / "final_population.npz").exists()
    assert [r["evaluations"] for r in records(dirs[0])] == [20]  # 2 x 10
