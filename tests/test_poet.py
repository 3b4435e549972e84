"""POET: accounting, transfer, creation (criteria, duplicates, admission, removal), ANNECS.

Fake evaluation functions only (no physics): ``counting_eval`` (the runner's trainable fake plus a
host callback that counts the rows of every eval_fn call on real, non-padding pairs) and
``det_eval`` (noise-free: 100 * weights[:, 0], minus 1000 in pit environments). The config is the
runner's smoke preset.
"""

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax.run import presets
from poetjax.stand_in import fake_eval_fn
from poetjax import ga, poet, terrain
from poetjax.poet import generation as poet_generation

CFG = presets.build_config("poet", "smoke")
GCFG = CFG.ga
P = GCFG.pop_size
M = CFG.max_pairs
COUNT = {"rows": 0}


def _count(rows, real):
    if bool(real):
        COUNT["rows"] += rows


def counting_eval(key, weights, legs, env):
    """The runner's fake fitness; counts rows of calls on real (non-padding) pairs.

    Padding slots hold an environment with every presence flag False and all-zero weights
    (``poet.pad_env`` / ``pad_population``); every real POET environment has roughness present.
    """
    real = env.has_roughness & jnp.any(weights != 0)
    jax.debug.callback(functools.partial(_count, weights.shape[0]), real)
    return fake_eval_fn(key, weights, legs, env)


def test_smoke_config_is_what_these_tests_assume():
    assert (M, CFG.num_children, CFG.max_admitted, P) == (4, 4, 2, 8)
    assert (CFG.transfer_every, CFG.create_every) == (2, 4)
    assert CFG.repro_threshold == -90.0 and CFG.mc_low < -100.0 and 300.0 < CFG.mc_high < 1000.0


def det_eval(key, weights, legs, env):
    return 100.0 * weights[:, 0] - 1000.0 * env.has_pit.astype(jnp.float32)


def _counted(fn):
    jax.effects_barrier()
    before = COUNT["rows"]
    out = jax.block_until_ready(fn())
    jax.effects_barrier()
    return out, COUNT["rows"] - before


def _pop(w0, fitness=None):
    """A population whose individual i has weights[:, 0] = w0[i] (other weights 0.01)."""
    w = jnp.full((P, 2720), 0.01, jnp.float32).at[:, 0].set(jnp.asarray(w0, jnp.float32))
    legs = jnp.tile(jnp.linspace(5.0, 50.0, 8, dtype=jnp.float32), (P, 1))
    f = jnp.zeros((P,), jnp.float32) if fitness is None else jnp.asarray(fitness, jnp.float32)
    return ga.Population(weights=w, legs=legs, fitness=f)


def _crafted(cfg, envs, pops, scores=None):
    """A state whose first len(envs) slots are active pairs with ids 0.. in the archive (the
    root envs[0], then children of the root admitted at generation 0)."""
    st = poet.init(jax.random.PRNGKey(0), cfg)
    n = min(len(envs), len(pops))
    arch = poet.archive.new(cfg.archive_capacity, envs[0])
    for i, (e, p) in enumerate(zip(envs[:n], pops[:n])):
        if i > 0:
            arch = poet.archive.insert(arch, True, terrain.feature_vector(e), e, 0, 0, -jnp.inf)
        st = st.replace(
            env=poet._put(st.env, i, e), pop=poet._put(st.pop, i, p),
            active=st.active.at[i].set(True), env_id=st.env_id.at[i].set(i),
            parent_id=st.parent_id.at[i].set(-1 if i == 0 else 0))
    st = st.replace(archive=arch)
    if scores is not None:
        st = st.replace(score=st.score.at[: len(scores)].set(jnp.asarray(scores, jnp.float32)))
    return st


ENVS = [terrain.flat(), terrain.make(roughness=1.0), terrain.make(roughness=0.0, pit_gap=(0.1, 0.8)),
        terrain.make(roughness=2.0)]


# --------------------------------------------------------------------------------------------------


def test_config_validation_names_field():
    with pytest.raises(ValueError, match=r"POETConfig\.mc_high"):
        poet.POETConfig(mc_low=300.0, mc_high=50.0, ga=GCFG)
    with pytest.raises(ValueError, match=r"POETConfig\.max_admitted = 5"):
        poet.POETConfig(max_pairs=3, max_admitted=5, ga=GCFG)
    with pytest.raises(ValueError, match=r"POETConfig\.score_top_k = 9 .*\[1, ga.pop_size = 8\]"):
        poet.POETConfig(score_top_k=9, ga=GCFG)
    with pytest.raises(ValueError, match=r"POETConfig\.archive_capacity"):
        poet.POETConfig(archive_capacity=2, ga=GCFG)
    hash(CFG)  # a static jit argument


def test_init():
    st = poet.init(jax.random.PRNGKey(0), CFG)
    assert st.active.tolist() == [True, False, False, False]
    chex.assert_trees_all_equal(st.archive, poet.archive.new(CFG.archive_capacity, terrain.flat()))
    assert int(st.archive.count) == 1 and bool(st.archive.mask[0])
    np.testing.assert_array_equal(st.archive.features[0], terrain.feature_vector(terrain.flat()))
    assert int(poet.evaluations(st)) == 0 and int(st.generation) == 0
    assert st.env_id.tolist() == [0, -1, -1, -1]


@pytest.mark.slow
def test_run_counters_add_up_to_eval_calls_and_order():
    st = poet.init(jax.random.PRNGKey(1), CFG)
    seen_t, seen_c, prev_total = [], [], 0
    for _ in range(9):
        g = int(st.generation)
        (st, m), rows = _counted(lambda: poet.step(st, CFG, counting_eval))
        assert int(m["evaluations"]) == int(poet.evaluations(st))
        assert rows == int(m["evaluations"]) - prev_total
        prev_total = int(m["evaluations"])
        if bool(m["did_transfer"]):
            seen_t.append(g)
        if bool(m["did_create"]):
            seen_c.append(g)
        assert int(st.active.sum()) <= CFG.max_pairs
    assert seen_t == [2, 4, 6, 8] and seen_c == [4, 8]
    assert int(st.active.sum()) >= 2, "a creation should have admitted children"
    assert int(st.generation) == 9
    total = int(st.evals_train + st.evals_transfer + st.evals_mc)
    assert total == int(poet.evaluations(st))

    # per kind, with several active pairs: each counter grows by exactly what eval_fn saw
    n = int(st.active.sum())
    (s2, _), rows = _counted(lambda: poet.transfer(st, CFG, counting_eval))
    assert rows == int(s2.evals_transfer - st.evals_transfer) == n * n * P
    (s3, info), rows = _counted(lambda: poet.create_environments(s2, CFG, counting_eval))
    assert rows == int(s3.evals_mc - s2.evals_mc) == int(info["children_valid"]) * n * P
    n3 = int(s3.active.sum())
    (s4, _), rows = _counted(lambda: poet._train_step_jit(s3, cfg=CFG, eval_fn=counting_eval))
    assert rows == int(s4.evals_train - s3.evals_train) == n3 * 2 * P
    # inactive slots are unchanged by training
    for i in np.flatnonzero(~np.asarray(s3.active)):
        np.testing.assert_array_equal(s4.pop.weights[i], s3.pop.weights[i])


def test_step_is_traceable():
    st = poet.init(jax.random.PRNGKey(1), CFG)
    out = jax.eval_shape(lambda s: poet.step(s, CFG, fake_eval_fn), st)
    assert out[0].generation.shape == ()


def test_transfer_copies_whole_only_if_strictly_better():
    pops = [_pop([1.0] + [0.5] * 7), _pop([2.0] + [0.1] * 7, fitness=np.arange(8)),
            _pop([1.0] * 8)]
    st = _crafted(CFG, ENVS, pops)
    new, info = poet.transfer(st, CFG, det_eval)
    # 3 pairs in 4 slots; scores: pop0 100, pop1 200, pop2 100 in envs 0, 1; pits: 1000 lower
    assert new.score.tolist() == [200.0, 200.0, -800.0, -np.inf]
    assert info["transfer_src"].tolist() == [1, -1, 1, -1]
    assert int(new.evals_transfer) == 3 * 3 * P
    for slot in (0, 1, 2):
        chex.assert_trees_all_equal(poet._take(new.pop, slot), pops[1])
    # ties never replace the incumbent
    tie = _crafted(CFG, ENVS, [_pop([1.0] * 8), _pop([1.0] * 8, fitness=np.ones(8)),
                               _pop([1.0] * 8)])
    new, info = poet.transfer(tie, CFG, det_eval)
    assert int(info["transfers"]) == 0
    chex.assert_trees_all_equal(new.pop, tie.pop)


def test_score_top_k_evaluates_only_the_best_stored():
    cfg = dataclasses.replace(CFG, score_top_k=3)
    # stored fitness ranks individuals 5, 6, 7 first; the best w0 (index 0) is not among them
    pop = _pop([9.0, 1, 1, 1, 1, 2.0, 3.0, 1.5], fitness=np.arange(8))
    (s, n), rows = _counted(lambda: poet.score(jax.random.PRNGKey(0), pop, terrain.flat(), cfg,
                                               counting_eval))
    assert rows == 3 and int(n) == 3
    s_det, _ = poet.score(jax.random.PRNGKey(0), pop, terrain.flat(), cfg, det_eval)
    assert float(s_det) == 300.0
    s_all, n_all = poet.score(jax.random.PRNGKey(0), pop, terrain.flat(), CFG, det_eval)
    assert float(s_all) == 900.0 and int(n_all) == P


def test_annecs_counts_admitted_envs_solved_later_once():
    st = _crafted(CFG, ENVS, [_pop([3.0] * 8)] * 3)
    new, _ = poet.transfer(st.replace(generation=jnp.int32(5)), CFG, det_eval)
    # env 1 solved (300 >= -90); env 2 (pits, -700) not; the root never counts
    assert int(new.archive.annecs) == 1
    assert new.archive.solved.tolist()[:3] == [-1, 5, -1]
    again, _ = poet.transfer(new.replace(generation=jnp.int32(7)), CFG, det_eval)
    assert int(again.archive.annecs) == 1 and int(again.archive.solved[1]) == 5


def _fake_children(cfg, feats_list, n_eligible=1):
    envs = terrain.stack([terrain.make(roughness=float(f)) for f in feats_list])
    return poet._Children(env=envs, features=terrain.feature_vector(envs),
                          parent_slot=jnp.zeros((len(feats_list),), jnp.int32),
                          valid=jnp.ones((len(feats_list),), bool),
                          n_eligible=jnp.int32(n_eligible))


def _fake_cross(scores, pops):
    n = len(scores)
    return poet.CrossResult(
        scores=jnp.zeros((n, CFG.max_pairs), jnp.float32),
        best_score=jnp.asarray(scores, jnp.float32), best_src=jnp.zeros((n,), jnp.int32),
        best_proposal=jnp.zeros((n,), bool), best_pop=jax.tree.map(lambda *x: jnp.stack(x), *pops),
        incumbent_score=jnp.full((n,), -jnp.inf, jnp.float32), evaluations=jnp.int32(0))


def test_difficulty_criterion_is_strict():
    cfg = dataclasses.replace(CFG, mc_low=50.0, mc_high=300.0)
    st = _crafted(cfg, ENVS[:1], [_pop([1.0] * 8)])
    above = np.nextafter(np.float32(50.0), np.float32(np.inf))
    below = np.nextafter(np.float32(300.0), np.float32(-np.inf))
    children = _fake_children(cfg, [2.0, 4.0, 6.0, 8.0])
    cross = _fake_cross([50.0, above, 300.0, below], [_pop([float(i)] * 8) for i in range(4)])
    new, info = poet._admit_jit(st, children, cross, cfg=cfg)
    assert info["child_passed"].tolist() == [False, True, False, True]
    assert int(info["admitted"]) == 2 and int(info["removed"]) == 0
    assert new.env_id.tolist() == [0, 1, 2, -1]  # free slots are used first
    assert set(new.archive.score[1:3].tolist()) == {float(above), float(below)}


def test_admission_most_novel_limit_and_oldest_removed():
    st = _crafted(CFG, ENVS, [_pop([1.0] * 8)] * 4).replace(generation=jnp.int32(40))
    # all 4 slots full; archive roughness 0, 1, 0 (+ pits), 2; child novelty grows with roughness
    children = _fake_children(CFG, [1.5, 9.0, 6.0, 4.0])
    pops = [_pop([float(10 + i)] * 8) for i in range(4)]
    new, info = poet._admit_jit(st, children, _fake_cross([100.0] * 4, pops), cfg=CFG)
    assert int(info["admitted"]) == 2 and int(info["removed"]) == 2
    # the two most novel (children 1 and 2) replace the oldest pairs (ids 0 then 1)
    assert new.env_id.tolist() == [4, 5, 2, 3]
    assert info["removed_ids"].tolist() == [0, 1]
    np.testing.assert_allclose(new.env.roughness[:2], [9.0, 6.0])
    for slot, c in ((0, 1), (1, 2)):
        chex.assert_trees_all_equal(poet._take(new.pop, slot), pops[c])
    assert new.archive.removed.tolist()[:6] == [40, 40, -1, -1, -1, -1]
    assert new.archive.admitted.tolist()[4:6] == [40, 40]
    assert new.archive.parent.tolist()[4:6] == [0, 0]
    assert int(new.archive.count) == 6 and int(new.active.sum()) == 4
    np.testing.assert_allclose(new.archive.features[4:6, 0], [9.0, 6.0])
    nov = np.asarray(info["child_novelty"])
    assert nov[1] > nov[2] > nov[3] > nov[0]


def test_no_admission_when_archive_full():
    cfg = dataclasses.replace(CFG, archive_capacity=3)
    st = _crafted(cfg, ENVS, [_pop([1.0] * 8)] * 3)  # a free slot, but the archive is full
    children = _fake_children(cfg, [5.0, 6.0, 7.0, 8.0])
    cross = _fake_cross([100.0] * 4, [_pop([1.0] * 8)] * 4)
    new, info = poet._admit_jit(st, children, cross, cfg=cfg)
    assert int(info["admitted"]) == 0 and new.env_id.tolist() == [0, 1, 2, -1]


def test_reproduction_criterion_strict_and_duplicates_dropped():
    st = _crafted(CFG, ENVS[:1], [_pop([1.0] * 8)], scores=[-90.0])  # == repro_threshold
    _, ch, _ = poet._make_children_jit(st, cfg=CFG)
    assert not bool(ch.valid.any()) and int(ch.n_eligible) == 0
    up = st.replace(score=st.score.at[0].set(np.nextafter(np.float32(-90), np.float32(0))))
    _, ch, _ = poet._make_children_jit(up, cfg=CFG)
    assert bool(ch.valid.any()) and int(ch.n_eligible) == 1
    f = np.asarray(ch.features)
    for i in np.flatnonzero(np.asarray(ch.valid)):
        assert not any(np.all(np.abs(f[i] - f[j]) <= 1e-4) for j in range(i))
    # an archive holding every child's features makes all of them duplicates
    arch = up.archive
    for i in range(len(f)):
        arch = poet.archive.insert(arch, True, f[i], terrain.flat(), 0, 0, 0.0)
    dup = up.replace(archive=arch)
    _, ch2, _ = poet._make_children_jit(dup, cfg=CFG)
    np.testing.assert_array_equal(ch2.features, ch.features)  # same key, same children
    assert not bool(ch2.valid.any())


def test_no_eligible_parent_costs_nothing():
    st = _crafted(CFG, ENVS[:1], [_pop([1.0] * 8)], scores=[-100.0])
    (new, info), rows = _counted(lambda: poet.create_environments(st, CFG, counting_eval))
    assert rows == 0 and int(new.evals_mc) == 0 and int(info["admitted"]) == 0


@pytest.mark.slow  # compiles GA generations inside the transfer (~10 s on 2 CPU cores)
def test_proposal_transfer_accounting():
    cfg = poet.POETConfig(max_pairs=2, num_children=2, max_admitted=1, archive_capacity=8,
                          proposal_transfer=True, proposal_generations=1, score_top_k=4, ga=GCFG)
    st = _crafted(cfg, ENVS[:2], [ga.init(jax.random.PRNGKey(i), GCFG) for i in range(2)])
    (new, _), rows = _counted(lambda: poet.transfer(st, cfg, counting_eval))
    assert rows == int(new.evals_transfer) == 2 * 2 * (2 * P * 1 + 4 + 4)


def test_checkpoint_of_the_21_field_state_is_refused_by_name(tmp_path):
    """A checkpoint of POETState before the archive sub-pytree (top-level ``archive_mask``, ...,
    commit 0edc97f) is refused with an error naming that layout, not restored into the new one."""
    from poetjax import checkpoint

    st = poet.init(jax.random.PRNGKey(0), CFG)
    a = st.archive
    old = {"env_id": st.env_id, "archive": a.features, "archive_mask": a.mask,
           "archive_count": a.count, "lineage_solved": a.solved, "annecs": a.annecs}
    with checkpoint.Checkpointer(tmp_path, "0" * 64) as ck:
        ck.save(2, old)
        with pytest.raises(checkpoint.CheckpointError,
                           match=r"another state layout: arrays only in the checkpoint: annecs, "
                                 r"archive, archive_count.*21-field POETState.*0edc97f"):
            ck.restore(st)
        chex.assert_trees_all_equal(ck.restore(old), old)


@pytest.mark.slow
def test_capacity_computes_only_active_slots_with_the_full_values():
    """Slots 0 and 2 of 4 active: training, transfer and creation on capacity 2 (the active slots
    compacted, each with its own slot's key) give the full computation's state and info; the
    schedule asks for the active count rounded up to a power of 2 (a creation too: its training
    takes the count after it, below), and a dispatch below the active count is refused by name."""
    pops = [ga.init(jax.random.PRNGKey(i), GCFG) for i in range(3)]
    st = _crafted(CFG, ENVS[:3], pops, scores=[50.0, 0.0, 60.0])
    st = st.replace(active=st.active.at[1].set(False))
    assert [poet.capacity_for(n, CFG) for n in (1, 2, 3, 4, 9)] == [1, 2, 4, 4, 4]
    for cap in (2, 3):
        full, f_stats = poet._train_step_jit(st, cfg=CFG, eval_fn=fake_eval_fn)
        part, p_stats = poet._train_step_jit(st, cfg=CFG, eval_fn=fake_eval_fn, capacity=cap)
        chex.assert_trees_all_equal(part, full)
        act = np.asarray(st.active)
        np.testing.assert_array_equal(np.asarray(p_stats.best_fitness)[act],
                                      np.asarray(f_stats.best_fitness)[act])
        chex.assert_trees_all_equal(poet.transfer(st, CFG, fake_eval_fn, capacity=cap),
                                    poet.transfer(st, CFG, fake_eval_fn))
        chex.assert_trees_all_equal(poet.create_environments(st, CFG, fake_eval_fn, capacity=cap),
                                    poet.create_environments(st, CFG, fake_eval_fn))
    assert poet.schedule(st, CFG) == (False, False, 2)
    assert poet.schedule(st.replace(generation=jnp.int32(4)), CFG) == (True, True, 2)
    with pytest.raises(ValueError, match="dispatch capacity = 1 is below the 2 active pairs"):
        poet.step(st, CFG, fake_eval_fn, dispatch=(False, False, 1))


@pytest.mark.slow
@pytest.mark.optimized  # bit-identity of separately compiled programs: holds for optimised code
@pytest.mark.parametrize("score", [-1000.0, 1000.0])
def test_a_creation_trains_on_the_pairs_active_after_it(score):
    """A creation generation split as the runners run it (``periodic``, then ``finish`` at
    ``training_dispatch``): the root pair alone computes 1 slot for the creation, then trains on
    1 slot when it is not eligible (score below repro_threshold: nothing admitted) and on 4 when
    2 children are admitted. Split, eager, or one traced program (room for max_admitted more),
    state and metrics equal the full computation's (all M slots), bit for bit (stand-in fitness)."""
    cfg = dataclasses.replace(CFG, transfer_every=3)
    st = poet.init(jax.random.PRNGKey(2), cfg)
    st = st.replace(generation=jnp.int32(cfg.create_every), score=st.score.at[0].set(score))
    dispatch = poet.schedule(st, cfg)
    assert dispatch == (False, True, 1) and poet.split(dispatch)
    assert not poet.split((True, False, 1))
    mid, t_info, c_info = jax.jit(lambda s: poet.periodic(s, cfg, fake_eval_fn, dispatch))(st)
    second = poet.training_dispatch(mid, dispatch, cfg)
    admitted = int(c_info["admitted"])
    assert (admitted > 0) == (score > cfg.repro_threshold)
    assert second == (False, True, 1 if admitted == 0 else 4) and int(mid.active.sum()) == 1 + admitted
    part, m_part = jax.jit(lambda s, t, c: poet.finish(s, t, c, cfg, fake_eval_fn, second))(
        mid, t_info, c_info)
    full, m_full = jax.jit(lambda s: poet.step(s, cfg, fake_eval_fn))(st)
    one, m_one = jax.jit(lambda s: poet.step(s, cfg, fake_eval_fn, dispatch))(st)
    eager, m_eager = poet.step(st, cfg, fake_eval_fn)
    for s_, m_ in ((part, m_part), (one, m_one), (eager, m_eager)):
        chex.assert_trees_all_equal(s_, full)
        chex.assert_trees_all_equal(m_, m_full)
