"""experiments.bench: one tiny end-to-end run (every section) whose JSON must be complete and sane.

The run (in-process, via ``main()``) traces and compiles six functions; with a warm persistent
compilation cache (conftest.py: the repository's ``.jax_cache`` unless ``JAX_COMPILATION_CACHE_DIR``
is set) it takes well under a minute, most of it tracing; a first run on a cold cache a few minutes.
"""

import contextlib
import io
import json
import math
import os

import numpy as np
import pytest

from experiments import bench
from poetjax import constraints, morphology, walker

BATCHES = (4,)  # one throughput program (each batch size compiles its own, ~40 s cold)
ARGS = ["--quick", "--batches", ",".join(map(str, BATCHES)), "--steps", "10", "--pen-batch", "8",
        "--pen-steps", "40", "--gym-steps", "100", "--ga-pop", "8", "--ga-steps", "20",
        "--host-devices", "2"]


def _finite_pos(x):
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    """One in-process ``main()`` run (the compilation cache comes from conftest.py); its JSON as
    written, and what it printed."""
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        ret = bench.main([*ARGS, "--json", str(out)])
    res = json.loads(out.read_text())
    assert res["env_steps_per_s"] == ret["env_steps_per_s"]
    return res, buf.getvalue()


@pytest.mark.slow
def test_throughput_fields(result):
    res, stdout = result
    assert res["cores"] == os.cpu_count() and res["cores"] >= 1
    assert res["device"]["platform"] and res["device"]["device_kind"]
    assert (res["dt"], res["substeps"], res["sweeps"], res["lock_passes"]) == (
        walker.DT, walker.SUBSTEPS, constraints.SOLVER_SWEEPS, constraints.LOCK_PASSES)
    assert res["batches"] == list(BATCHES) and res["steps"] == 10
    for b in BATCHES:
        r = res["throughput"][str(b)]
        assert r["env_steps"] == b * 10
        assert r["env_steps_per_s"] == pytest.approx(b * 10 / r["run_s"], rel=1e-12)
        assert len(r["calls_s"]) == bench.LOCKSTEP_REPEATS == bench.GYM_REPEATS
        assert r["calls_s"][:2] == [r["first_call_s"], r["second_call_s"]]
        assert r["run_s"] == min(r["calls_s"])
        for k in ("env_steps_per_s", "compile_s", "first_call_s", "run_s", "peak_mem_mb"):
            assert _finite_pos(r[k]), (b, k, r[k])
        assert res["env_steps_per_s"][str(b)] == r["env_steps_per_s"]
        assert res["compile_s"][str(b)] == r["compile_s"]
        assert res["peak_mem_mb"][str(b)] == r["peak_mem_mb"]
        assert 0.0 <= r["frac_fell"] <= 1.0 and r["frac_nonfinite"] == 0.0 and r["all_obs_finite"]
    assert "env-steps/s" in stdout and "penetration" in stdout


@pytest.mark.slow
def test_gym_and_ratio(result):
    res, _ = result
    g = res["gym"]
    assert "BipedalWalker" in g["env_id"] and g["steps"] == 100
    assert g["repeats"] == 3 and g["env_steps_per_s"] == max(g["repeat_env_steps_per_s"])
    assert _finite_pos(res["gym_env_steps_per_s"]) and res["gym_env_steps_per_s"] == g["env_steps_per_s"]
    assert res["ratio_batch"] == max(BATCHES)  # 768 was not run
    # the ratio batch's program ran once before each gymnasium run (paired rounds): best / best
    paired = g["paired_env_steps_per_s"]
    assert len(paired) == 3 and all(_finite_pos(v) for v in paired)
    assert res["ratio_env_steps_per_s"] == max(paired)
    expect = max(paired) / (res["gym_env_steps_per_s"] * res["cores"])
    assert res["ratio_vs_gymnasium_machine"] == expect and _finite_pos(expect)
    assert res["ratio_per_round"] == [p / (q * res["cores"]) for p, q in
                                      zip(paired, g["repeat_env_steps_per_s"])]
    one = res["env_steps_per_s"][str(res["ratio_batch"])] / (res["gym_env_steps_per_s"] * res["cores"])
    assert res["ratio_vs_gymnasium_machine_one_device"] == one


@pytest.mark.slow
def test_penetration(result):
    res, _ = result
    p = res["penetration"]
    assert p["episodes"] >= 8 and p["horizon"] == 40
    assert set(p["terrains"]) >= {"rough", "pits", "stairs", "stumps"}
    assert {"low", "high"} <= set(p["body_kinds"])
    assert 0.0 <= res["p95_penetration_m"] <= res["worst_penetration_m"]
    assert math.isfinite(res["worst_penetration_m"])
    assert 0.0 <= res["frac_past_5cm"] <= 1.0 and 0.0 <= res["frac_past_20cm"] <= res["frac_past_5cm"]
    assert res["worst_penetration_m"] == max(p["worst_by_terrain_m"].values())
    assert 0.0 <= res["p95_limit_overshoot_rad"] <= res["worst_limit_overshoot_rad"] < 1.0
    assert res["worst_limit_overshoot_rad"] == max(p["worst_limit_overshoot_by_body_rad"].values())
    assert 0 < p["env_steps"] <= p["episodes"] * p["horizon"]
    assert set(res["mixes"]) == set(bench.MIXES) and res["mixes"]["flat_mix"] == p
    for name, m in res["mixes"].items():  # box corners and terrain corners, both measured
        assert 0.0 <= m["p95_vertex_penetration_m"] <= m["worst_vertex_penetration_m"] < 0.5, name
        assert m["worst_vertex_penetration_m"] == max(m["worst_vertex_by_terrain_m"].values())
        assert m["nonfinite_episodes"] == round(m["frac_nonfinite"] * m["episodes"])
    assert res["mixes"]["obstacle_mix"]["terrains"] == [n for n, _ in bench.obstacle_mix()]
    assert res["nonfinite_episodes"] == sum(m["nonfinite_episodes"] for m in res["mixes"].values())


@pytest.mark.slow
def test_ga(result):
    res, _ = result
    g = res["ga"]
    assert g["label"] == "quick (reduced)"
    assert (g["pop_size"], g["rollouts"], g["max_steps"]) == (8, 4, 20)
    assert g["evaluations_per_generation"] == 2 * 8
    # the timed generation's summed episode lengths: 2P evaluations x 4 episodes of 1..20 steps
    assert 2 * 8 * 4 <= g["env_steps"] <= g["max_env_steps_per_generation"] == 2 * 8 * 4 * 20
    assert g["env_steps_per_s"] == g["env_steps"] / g["seconds_per_generation"]
    assert _finite_pos(res["ga_seconds_per_generation"])
    assert res["ga_seconds_per_generation"] == g["seconds_per_generation"]
    assert res["ga_settings"] == {"label": "quick (reduced)", "pop_size": 8, "rollouts": 4,
                                  "max_steps": 20, "terrain": "flat"}


@pytest.mark.slow
def test_run_section_times_the_runners_own_generations(result):
    """Section 5: the smoke preset's Static run by the runner (``--quick``: 2 generations); the
    figure is generation 2's recorded step, the wall between generations holds each step."""
    from poetjax.run import presets

    res, stdout = result
    rr = res["run"]
    assert (rr["method"], rr["preset"], rr["seed"], rr["generations"]) == ("static", "smoke", 0, 2)
    assert (rr["pop_size"], rr["rollouts"], rr["max_steps"]) == (8, 4, presets.HORIZON["smoke"])
    assert len(rr["step_seconds"]) == len(rr["wall_seconds"]) == len(rr["env_steps"]) == 2
    assert all(w >= s > 0 for w, s in zip(rr["wall_seconds"], rr["step_seconds"]))
    # a generation: 2P evaluations of 4 episodes, each 1..100 steps
    assert all(2 * 8 * 4 <= n <= 2 * 8 * 4 * 100 for n in rr["env_steps"])
    assert rr["median_step_seconds"] == rr["max_step_seconds"] == rr["step_seconds"][1]
    assert rr["first_generation_s"] == rr["step_seconds"][0]
    assert rr["env_steps_per_s"] == rr["env_steps"][1] / rr["step_seconds"][1]
    assert all(math.isfinite(f) for f in rr["best_fitness"])
    assert "Static run [smoke]" in stdout and "generations 2-2" in stdout


@pytest.mark.slow
def test_compiles_are_recorded_per_section(result):
    """``compiles``: every XLA build of the process, split by the section that made it; the
    sections' counts and seconds add up to the totals, and the programs each section needs (the
    lockstep, the penetration episodes, the GA generation) are built in it, compiled or loaded."""
    res, stdout = result
    cp = res["compiles"]
    # --quick runs neither the all-cores rounds nor the stages; "setup": the keys split before them
    names = list(cp["sections"])
    assert names[names[0] == "setup":] == ["throughput", "penetration", "gym", "ga", "run", "devices"]
    secs = cp["sections"].values()
    for k in ("builds", "compiles", "cache_hits"):
        assert sum(c[k] for c in secs) == cp[k]
    for k in ("compile_s", "trace_lower_s"):
        assert sum(c[k] for c in secs) == pytest.approx(cp[k], abs=1e-2)
    for name, c in cp["sections"].items():
        assert c["builds"] == c["compiles"] + c["cache_hits"], name
        assert c["compile_s"] >= 0.0 and c["trace_lower_s"] >= 0.0, name
        cost = [p["compile_s"] + p["trace_lower_s"] for p in c["programs"]]
        assert len(cost) <= bench.SECTION_TOP and cost == sorted(cost, reverse=True), name
        assert all(p["builds"] == p["compiles"] + p["cache_hits"] for p in c["programs"]), name
    for name in ("throughput", "penetration", "ga"):  # each traces and builds its physics program
        assert cp["sections"][name]["builds"] >= 1 and cp["sections"][name]["trace_lower_s"] > 0
    assert any("generation" in p["program"] for p in cp["sections"]["ga"]["programs"])
    line = next(x for x in stdout.splitlines() if x.startswith("compiling: "))
    assert f"{cp['compiles']} programs compiled" in line and "throughput" in line


def test_level_mix_has_extreme_bodies_and_all_terrains():
    import jax

    legs, params, t_idx, kind = bench.level_batch(jax.random.PRNGKey(0), 20)
    legs = np.asarray(legs)
    assert legs.shape == (20, 8) and params.roughness.shape == (20,)
    assert any(np.array_equal(row, morphology.LOW) for row in legs)
    assert any(np.array_equal(row, morphology.HIGH) for row in legs)
    pairs = set(zip(t_idx.tolist(), kind.tolist()))
    assert len(pairs) == len(bench.terrain_mix()) * len(bench.BODY_KINDS)
    assert np.all(np.asarray(params.has_pit)[t_idx == 1])


def test_cli_rejects_bad_batches():
    with pytest.raises(SystemExit):
        bench.build_parser().parse_args(["--batches", "1,0"])
    with pytest.raises(SystemExit):
        bench.build_parser().parse_args(["--batches", "a"])
    assert bench.build_parser().parse_args(["--batches", "1,64,1"]).batches == [1, 64]


@pytest.mark.slow
def test_device_section_compares_one_and_forced_host_devices(result):
    """Section 6 on the CPU: the batch split over 2 forced host devices (a subprocess) against
    the one-device figure of section 1 at the same batch."""
    res, stdout = result
    dv = res["devices"]
    assert dv["backend"] == "cpu" and dv["host_devices_forced"] and dv["batch"] == max(BATCHES)
    assert set(dv["by_devices"]) == {"1", "2"}
    assert dv["by_devices"]["1"] == res["env_steps_per_s"][str(max(BATCHES))]
    sh = dv["sharded"]
    assert sh["devices"] == 2 and sh["batch"] == max(BATCHES) and sh["steps"] == 10
    assert sh["env_steps_per_s_per_device"] == pytest.approx(sh["env_steps_per_s"] / 2)
    assert dv["per_device"]["2"] == sh["env_steps_per_s_per_device"]
    assert dv["ratio_sharded_vs_1"] == pytest.approx(dv["by_devices"]["2"] / dv["by_devices"]["1"])
    assert sh["frac_nonfinite"] == 0.0 and sh["all_obs_finite"]
    assert "devices (forced host devices" in stdout


@pytest.mark.slow
def test_device_check_runs_the_accelerator_sections_and_writes_each(result, tmp_path):
    """experiments.device_check (the GPU run's script) at the module run's shapes (its programs
    come from the cache): the lockstep and GA figures, and the JSON written as it goes."""
    from experiments import device_check

    out = tmp_path / "device.json"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        ret = device_check.main(["--batches", "4", "--steps", "10", "--ga-pop", "8",
                                 "--ga-steps", "20", "--json", str(out)])
    saved = json.loads(out.read_text())
    assert saved["device"] == result[0]["device"] and saved["steps"] == 10
    r = saved["throughput"]["4"]
    assert r["env_steps"] == 40 and _finite_pos(r["env_steps_per_s"])
    assert r["env_steps_per_s"] == pytest.approx(40 / r["run_s"], rel=1e-12)
    assert r["frac_nonfinite"] == 0.0 and r["all_obs_finite"]
    g = saved["ga"]
    assert (g["pop_size"], g["rollouts"], g["max_steps"]) == (8, 4, 20)
    assert g["label"] == "custom (reduced)"
    assert 2 * 8 * 4 <= g["env_steps"] <= 2 * 8 * 4 * 20
    assert _finite_pos(g["seconds_per_generation"])
    assert saved["wall_s"] == pytest.approx(ret["wall_s"]) and "env-steps/s" in buf.getvalue()
    bad = r"--ga-pop: GAConfig\.pop_size = 7 is invalid: must be an even"  # the GA's own rule
    with pytest.raises(SystemExit, match=bad):
        device_check.main(["--ga-pop", "7"])
