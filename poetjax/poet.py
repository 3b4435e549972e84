"""POET with a GA agent-population per environment (REFERENCE §5, paper §2.1 and §3).

The agent optimiser is ``cfg.optimizer``: the paper's GA (default) or OpenAI-ES on the controller
with a fixed body (Wang et al. 2019; ``poetjax.es``, protocol in ``poetjax.optimizers``). With ES a
slot's "population" is an ``es.ESState`` (one mean, P = 1), a generation costs 2K + 1 evaluations
and a score 1; a copied agent (transfer, admission) gets a fresh optimiser (``es.reset``).

Everything lives in one ``POETState`` pytree of **fixed capacity**: ``max_pairs`` (M) pair slots with
an ``active`` mask, and an archive of ``archive_capacity`` (C) environments. Shapes never change
during a run, so every function compiles once.

Pair slots
    A slot holds an environment (``EnvParams``), an agent-population (``ga.Population``), its
    environment id, parent id and last score. Slots that were never used are *padding*: an
    environment with every presence flag False and a population of all-zero weights. Padding lanes
    are computed by the vmapped calls (fixed shapes) but never count as evaluations and never
    influence a result.

Environment ids, archive and lineage
    Environment ids are archive rows: the root (flat) environment is id 0, the n-th admitted child
    id n. The archive holds the feature vector (C, 8) and the full ``EnvParams`` [C] of every
    environment ever admitted; ``lineage_*`` arrays [C] record parent id, generation admitted,
    generation removed (-1: still active / never), generation first solved (-1: never) and the score
    it was admitted with. If the archive ever fills up, no more children are admitted (the runner
    warns when ``archive_capacity`` is below the bound ``POETConfig.archive_bound()``).

Score
    ``score`` of a population in an environment = the best fresh ``eval_fn`` fitness (mean of
    ``ga.rollouts`` rollouts) among its ``score_top_k`` individuals ranked by stored fitness (default:
    the whole population). A pair's ``score`` field is refreshed at every transfer step (the score of
    the population the pair holds after the transfer; with a single pair the transfer step only
    scores it, which is how the root pair qualifies for reproduction) and set at admission (the
    child's score). The GA's own best survivor fitness is kept separately as ``train_best`` (it is
    a max over more, selected, noisy samples, so it is not used for the criteria).

One POET generation (``step``), with ``g`` = completed generations before the step:
    1. if ``g > 0`` and ``g % transfer_every == 0``: ``transfer``;
    2. if ``g > 0`` and ``g % create_every == 0``: ``create_environments`` (after the transfer, so
       the reproduction criterion uses fresh scores when ``create_every`` is a multiple of
       ``transfer_every``, as in the paper: 40 = 8 x 5);
    3. one GA generation for every active pair (``train_step``); ``g += 1``.
    This is REFERENCE §5's "per 5-generation block: transfer; (every 40) create; 5 GA generations":
    block b starts at g = 5b, so transfers happen at g = 5, 10, ... and creations at g = 40, 80, ...
    (nothing happens before the first generation: there is one untrained pair, and the paper's code
    also starts by training). The root pair is the only pair until the first creation.

ANNECS (Wang et al. 2020, "accumulated number of novel environments created and solved"):
    the number of environments *admitted* by ``create_environments`` (so they passed the difficulty
    criterion when created; the root is not counted) whose pair later reached a score
    ``>= repro_threshold`` at some transfer step while the environment was active. Each environment
    counts once (``lineage_solved`` holds the generation it was first solved); the count never
    decreases, also when the environment is later removed. ``POETState.annecs`` is kept up to date and
    logged every generation.

Evaluation accounting (one evaluation = one individual's multi-rollout fitness = one ``eval_fn``
row): training adds 2P (ES: 2K + 1) per active pair per generation (``GenStats.evaluations``); a
transfer adds
``n_active**2 * score_k`` (plus, with proposal transfer, ``n_active**2 * (2P * proposal_generations +
score_k)``); a creation adds ``n_valid_children * n_active * score_k``. Children that are skipped
(no eligible parent, duplicates of the archive or of an earlier child) cost nothing: their
evaluation is skipped by ``lax.cond``. ``evaluations(state)`` is the sum of the three counters.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from poetjax.checks import field_error, is_int as _is_int, is_real as _is_real

from poetjax import env_mutation, ga, novelty, optimizers, terrain
from poetjax.ordered import ordered_sum
from poetjax.es import ESConfig
from poetjax.ga import EvalFn, GAConfig
from poetjax.terrain import EnvParams

INT32_MAX = np.iinfo(np.int32).max
BUDGET_MAX = 2_000_000_000  # counters are int32; keep room for one generation of overshoot


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class POETConfig:
    """POET hyper-parameters (paper defaults, REFERENCE §5). Frozen and hashable (a static jit arg).

    ``score_top_k = None`` scores a population with all its individuals (REFERENCE: "the best
    individual's 4-rollout mean, freshly evaluated"); an int k freshly evaluates only the k best by
    stored fitness (cheaper, k evaluations per score). ``proposal_transfer`` additionally trains every
    candidate population for ``proposal_generations`` GA generations in the target environment
    before scoring it (the paper uses direct transfer only). ``budget`` is an optional cap on the
    total number of evaluations of a run (training, transfers and minimal-criterion checks together;
    checked by the runner between generations); ``None`` (the default, as in the paper): no cap, the
    run's length is its number of generations (the runner's ``--generations``, 1000 in the paper:
    the root pair trains as long as a Static run).

    ``optimizer`` picks the agent optimiser of every pair (``poetjax.optimizers``): ``"ga"`` (the
    paper's GA, config ``ga``) or ``"es"`` (OpenAI-ES on the controller with a fixed body, as in
    Wang et al.'s POET, config ``es``; a pair's score is then its mean's fresh fitness, one
    evaluation, and ``score_top_k`` is ignored).
    """

    max_pairs: int = 20
    transfer_every: int = 5
    create_every: int = 40
    repro_threshold: float = 200.0
    mc_low: float = 50.0
    mc_high: float = 300.0
    num_children: int = 20
    max_admitted: int = 2
    archive_capacity: int = 1024
    novelty_k: int = 5
    proposal_transfer: bool = False
    proposal_generations: int = 1
    score_top_k: int | None = None
    budget: int | None = None
    ga: GAConfig = dataclasses.field(default_factory=GAConfig)
    optimizer: str = "ga"
    es: ESConfig = dataclasses.field(default_factory=ESConfig)

    def __post_init__(self):
        bad = field_error(self)

        if not isinstance(self.ga, GAConfig):
            bad("ga", "a poetjax.ga.GAConfig")
        optimizers.check(self.optimizer, self, "POETConfig")
        for field in ("max_pairs", "transfer_every", "create_every", "num_children", "novelty_k",
                      "proposal_generations"):
            if not _is_int(getattr(self, field)) or getattr(self, field) < 1:
                bad(field, "an int >= 1")
        for field in ("repro_threshold", "mc_low", "mc_high"):
            if not _is_real(getattr(self, field)):
                bad(field, "a finite number")
        if not float(self.mc_low) < float(self.mc_high):
            bad("mc_high", f"greater than mc_low = {self.mc_low}")
        hi = min(self.num_children, self.max_pairs)
        if not _is_int(self.max_admitted) or not 1 <= self.max_admitted <= hi:
            bad("max_admitted", f"an int in [1, min(num_children, max_pairs) = {hi}]")
        if not _is_int(self.archive_capacity) or self.archive_capacity < 1 + self.max_admitted:
            bad("archive_capacity", f"an int >= 1 + max_admitted = {1 + self.max_admitted}")
        if not isinstance(self.proposal_transfer, (bool, np.bool_)):
            bad("proposal_transfer", "a bool")
        if self.score_top_k is not None and (not _is_int(self.score_top_k)
                                             or not 1 <= self.score_top_k <= self.ga.pop_size):
            bad("score_top_k", f"None or an int in [1, ga.pop_size = {self.ga.pop_size}]")
        if self.budget is not None and (not _is_int(self.budget)
                                        or not 1 <= self.budget <= BUDGET_MAX):
            bad("budget", f"None (no cap) or an int in [1, {BUDGET_MAX}]")

    @property
    def score_k(self) -> int:
        """How many evaluations one score costs (GA: individuals evaluated; ES: 1)."""
        opt, ocfg = optimizers.of(self)
        return opt.evaluations_per_score(ocfg, self.score_top_k)

    def archive_bound(self, generations: int | None = None) -> int:
        """Archive rows a run can need at most: the root plus ``max_admitted`` per creation, over
        ``generations`` generations or as many as the budget allows for a single pair (2P
        evaluations each for the GA, 2K + 1 for ES), whichever is fewer. ValueError when neither
        bounds the run."""
        opt, ocfg = optimizers.of(self)
        bounds = [] if generations is None else [int(generations)]
        if self.budget is not None:
            bounds.append(self.budget // opt.evaluations_per_generation(ocfg) + 1)
        if not bounds:
            raise ValueError("archive_bound: the run has neither a generation limit nor a budget")
        return 1 + self.max_admitted * (min(bounds) // self.create_every)


Config = POETConfig
name = "poet"


# --------------------------------------------------------------------------------------------------
# State
# --------------------------------------------------------------------------------------------------


@flax.struct.dataclass
class POETState:
    """The whole POET run state (one checkpointable pytree). M = max_pairs, C = archive_capacity.

    env [M] EnvParams; pop [M] ga.Population (weights (M, P, 2720), legs (M, P, 8), fitness (M, P);
    with ``optimizer="es"`` an ``es.ESState`` [M], P = 1, with its optax state);
    active (M,) bool; env_id, parent_id (M,) int32 (-1: padding / root's parent); score,
    train_best (M,) float32 (-inf: not yet scored / trained); archive (C, 8) float32 feature
    vectors, archive_mask (C,) bool, archive_count () int32, archive_env [C] EnvParams;
    lineage_parent, lineage_admitted, lineage_removed, lineage_solved (C,) int32 (-1: none);
    lineage_score (C,) float32; annecs () int32; generation () int32 (completed generations);
    evals_train, evals_transfer, evals_mc () int32; key (2,) uint32.
    """

    env: EnvParams
    pop: ga.Population  # or es.ESState (cfg.optimizer == "es")
    active: jax.Array
    env_id: jax.Array
    parent_id: jax.Array
    score: jax.Array
    train_best: jax.Array
    archive: jax.Array
    archive_mask: jax.Array
    archive_count: jax.Array
    archive_env: EnvParams
    lineage_parent: jax.Array
    lineage_admitted: jax.Array
    lineage_removed: jax.Array
    lineage_solved: jax.Array
    lineage_score: jax.Array
    annecs: jax.Array
    generation: jax.Array
    evals_train: jax.Array
    evals_transfer: jax.Array
    evals_mc: jax.Array
    key: jax.Array


def _where(mask: jax.Array, a, b):
    """Leaf-wise ``where`` of two pytrees whose leaves have ``mask``'s shape as leading axes."""
    def sel(x, y):
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim)), x, y)
    return jax.tree.map(sel, a, b)


def _take(tree, idx):
    return jax.tree.map(lambda x: x[idx], tree)


def _put(tree, idx, value, do=True):
    """Set row ``idx`` of every leaf to ``value``'s leaf where ``do`` (a no-op otherwise)."""
    return jax.tree.map(lambda x, v: x.at[idx].set(jnp.where(do, jnp.asarray(v, x.dtype), x[idx])),
                        tree, value)


def _broadcast(tree, n: int):
    return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n,) + jnp.shape(x)), tree)


def pad_env() -> EnvParams:
    """The padding environment of unused slots: all values 0, every presence flag False."""
    z2 = jnp.zeros((2,), jnp.float32)
    f = jnp.bool_(False)
    return EnvParams(roughness=jnp.float32(0.0), pit_gap=z2, stump_height=z2, stair_height=z2,
                     stair_steps=jnp.int32(0), has_roughness=f, has_pit=f, has_stump=f, has_stair=f)


def pad_population(gcfg: GAConfig) -> ga.Population:
    """The padding population of unused slots: all-zero weights, default legs, fitness -inf
    (``optimizers.GA.pad``; ES: ``es.pad``)."""
    return optimizers.GA.pad(gcfg)


def init(key: jax.Array, cfg: POETConfig) -> POETState:
    """One flat root pair (id 0, in slot 0) with a fresh population; the archive holds the root.

    (Jitted internally: one small compilation instead of many eager ops.)
    """
    return _init_jit(key, terrain.flat(), cfg=cfg)


def _init(key: jax.Array, root: EnvParams, cfg: POETConfig) -> POETState:
    k_pop, k_state = jax.random.split(key)
    m, c = cfg.max_pairs, cfg.archive_capacity
    opt, ocfg = optimizers.of(cfg)
    env = _put(_broadcast(pad_env(), m), 0, root)
    pop = _put(_broadcast(opt.pad(ocfg), m), 0, opt.init(k_pop, ocfg))
    neg1_m = jnp.full((m,), -1, jnp.int32)
    neg1_c = jnp.full((c,), -1, jnp.int32)
    return POETState(
        env=env, pop=pop,
        active=jnp.zeros((m,), bool).at[0].set(True),
        env_id=neg1_m.at[0].set(0), parent_id=neg1_m,
        score=jnp.full((m,), -jnp.inf, jnp.float32),
        train_best=jnp.full((m,), -jnp.inf, jnp.float32),
        archive=jnp.zeros((c, 8), jnp.float32).at[0].set(terrain.feature_vector(root)),
        archive_mask=jnp.zeros((c,), bool).at[0].set(True),
        archive_count=jnp.int32(1),
        archive_env=_put(_broadcast(pad_env(), c), 0, root),
        lineage_parent=neg1_c, lineage_admitted=neg1_c.at[0].set(0), lineage_removed=neg1_c,
        lineage_solved=neg1_c, lineage_score=jnp.full((c,), -jnp.inf, jnp.float32),
        annecs=jnp.int32(0), generation=jnp.int32(0),
        evals_train=jnp.int32(0), evals_transfer=jnp.int32(0), evals_mc=jnp.int32(0),
        key=k_state,
    )


_init_jit = jax.jit(_init, static_argnames=("cfg",))


def evaluations(state) -> jax.Array:
    """Total evaluations () int32 spent so far (training + transfer + minimal-criterion checks)."""
    return state.evals_train + state.evals_transfer + state.evals_mc


# --------------------------------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------------------------------


def score(key: jax.Array, pop: ga.Population, env_params: EnvParams, cfg: POETConfig,
          eval_fn: EvalFn) -> tuple[jax.Array, jax.Array]:
    """Score of one population in one environment: (best fresh fitness () float32, evaluations ()).

    GA: freshly evaluates the ``cfg.score_k`` individuals with the highest stored fitness (all of
    them by default) with one ``eval_fn`` call and returns the best result (NaN counts as -inf).
    ES: the mean's fresh fitness (1 evaluation). See ``optimizers``.
    """
    opt, _ = optimizers.of(cfg)
    return opt.score(key, pop, env_params, eval_fn, cfg.score_k)


class CrossResult(NamedTuple):
    """Every population slot scored in every environment slot of a batch (``_cross_score``).

    scores (Ne, Mp) direct scores (-inf where either is masked); best_score, incumbent_score (Ne,);
    best_src (Ne,) int32 slot of the best candidate; best_proposal (Ne,) bool (the best is a
    proposal-trained copy); best_pop [Ne] Population (a copy of the best candidate); evaluations ().
    """

    scores: jax.Array
    best_score: jax.Array
    best_src: jax.Array
    best_proposal: jax.Array
    best_pop: ga.Population
    incumbent_score: jax.Array
    evaluations: jax.Array


def _train_generations(key, pop, env, n, cfg, eval_fn):
    opt, ocfg = optimizers.of(cfg)

    def body(p, k):
        return opt.generation(k, p, env, ocfg, eval_fn)[0], None
    return jax.lax.scan(body, pop, jax.random.split(key, n))[0]


def _cross_score(key, pops, pop_mask, envs, env_mask, incumbent, cfg: POETConfig, eval_fn: EvalFn,
                 proposal: bool) -> CrossResult:
    """Score every population slot (``pops`` [Mp], masked by ``pop_mask``) in every environment slot
    (``envs`` [Ne], masked by ``env_mask``); ``incumbent`` (Ne,) is the slot whose direct score is the
    environment's incumbent (-1: none).

    ``lax.map`` over environments, each a ``lax.cond`` (masked environments cost nothing) around
    one vmapped scoring of all population slots, so the work is ``n_env x Mp`` scorings, not
    ``Ne x Mp``. The best candidate is picked per environment (first maximum: direct before
    proposal, lower slot first), so only one population per environment is returned.
    """
    ne, mp = env_mask.shape[0], pop_mask.shape[0]
    neg = jnp.full((mp,), -jnp.inf, jnp.float32)

    def one_env(args):
        kj, env, on, inc = args

        def run(_):
            k_dir, k_train, k_prop = jax.random.split(kj, 3)
            s = jax.vmap(lambda kk, p: score(kk, p, env, cfg, eval_fn)[0])(
                jax.random.split(k_dir, mp), pops)
            s = jnp.where(pop_mask, s, -jnp.inf)
            if proposal:
                trained = jax.vmap(lambda kk, p: _train_generations(
                    kk, p, env, cfg.proposal_generations, cfg, eval_fn))(
                    jax.random.split(k_train, mp), pops)
                sp = jax.vmap(lambda kk, p: score(kk, p, env, cfg, eval_fn)[0])(
                    jax.random.split(k_prop, mp), trained)
                sp = jnp.where(pop_mask, sp, -jnp.inf)
                allv = jnp.concatenate([s, sp])
                b = jnp.argmax(allv).astype(jnp.int32)
                is_prop = b >= mp
                src = jnp.where(is_prop, b - mp, b)
                best_pop = _where(is_prop, _take(trained, src), _take(pops, src))
                best = allv[b]
            else:
                src = jnp.argmax(s).astype(jnp.int32)
                is_prop = jnp.bool_(False)
                best_pop = _take(pops, src)
                best = s[src]
            inc_s = jnp.where(inc >= 0, s[jnp.clip(inc, 0, mp - 1)], -jnp.inf)
            return s, best, src, is_prop, best_pop, inc_s

        def skip(_):
            return (neg, jnp.float32(-jnp.inf), jnp.int32(-1), jnp.bool_(False), _take(pops, 0),
                    jnp.float32(-jnp.inf))

        return jax.lax.cond(on, run, skip, None)

    keys = jax.random.split(key, ne)
    s, best, src, is_prop, best_pop, inc_s = jax.lax.map(one_env, (keys, envs, env_mask, incumbent))
    opt, ocfg = optimizers.of(cfg)
    best_pop = jax.vmap(lambda p: opt.reset(p, ocfg))(best_pop)  # a copied agent (ES: fresh Adam)
    per_pair = cfg.score_k + (opt.evaluations_per_generation(ocfg) * cfg.proposal_generations
                              + cfg.score_k if proposal else 0)
    n_evals = (env_mask.sum(dtype=jnp.int32) * pop_mask.sum(dtype=jnp.int32) * per_pair)
    return CrossResult(scores=s, best_score=best, best_src=src, best_proposal=is_prop,
                       best_pop=best_pop, incumbent_score=inc_s, evaluations=n_evals)


_cross_score_jit = jax.jit(_cross_score, static_argnames=("cfg", "eval_fn", "proposal"))


def _mark_solved(state: POETState, cfg: POETConfig) -> POETState:
    """Record, once, the generation at which each admitted (non-root) environment is first solved."""
    c = cfg.archive_capacity
    ids = state.env_id
    solved = state.active & (state.score >= cfg.repro_threshold) & (ids > 0)
    first = solved & (state.lineage_solved[jnp.clip(ids, 0, c - 1)] < 0)
    lineage_solved = state.lineage_solved.at[jnp.where(first, ids, c)].set(
        state.generation, mode="drop")
    annecs = jnp.sum((lineage_solved >= 0) & (jnp.arange(c) > 0), dtype=jnp.int32)
    return state.replace(lineage_solved=lineage_solved, annecs=annecs)


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------


def train_step(state: POETState, cfg: POETConfig, eval_fn: EvalFn) -> tuple[POETState, ga.GenStats]:
    """One GA (or ES) generation for every active pair, one vmapped ``generation`` over all M slots.

    Inactive slots are computed (fixed shapes) but their population is left unchanged and their
    evaluations are not counted. Increments ``generation``. Returns the GenStats batched [M]
    (meaningless on inactive slots).
    """
    key, sub = jax.random.split(state.key)
    keys = jax.random.split(sub, cfg.max_pairs)
    opt, ocfg = optimizers.of(cfg)
    new_pop, stats = jax.vmap(lambda k, p, e: opt.generation(k, p, e, ocfg, eval_fn))(
        keys, state.pop, state.env)
    act = state.active
    n = jnp.sum(jnp.where(act, stats.evaluations, 0), dtype=jnp.int32)
    return state.replace(
        pop=_where(act, new_pop, state.pop),
        train_best=jnp.where(act, stats.best_fitness, state.train_best),
        evals_train=state.evals_train + n,
        generation=state.generation + 1,
        key=key,
    ), stats


_train_step_jit = jax.jit(train_step, static_argnames=("cfg", "eval_fn"))


# --------------------------------------------------------------------------------------------------
# Transfer
# --------------------------------------------------------------------------------------------------


def _empty_transfer_info(cfg: POETConfig) -> dict:
    return {"transfers": jnp.int32(0), "transfer_src": jnp.full((cfg.max_pairs,), -1, jnp.int32),
            "transfer_proposal": jnp.zeros((cfg.max_pairs,), bool)}


def _transfer_apply(state: POETState, cross: CrossResult, cfg: POETConfig):
    act = state.active
    replace = act & (cross.best_score > cross.incumbent_score)
    new_score = jnp.where(act, jnp.where(replace, cross.best_score, cross.incumbent_score),
                          state.score)
    state = state.replace(pop=_where(replace, cross.best_pop, state.pop), score=new_score,
                          evals_transfer=state.evals_transfer + cross.evaluations)
    state = _mark_solved(state, cfg)
    src_ids = jnp.where(replace, state.env_id[jnp.clip(cross.best_src, 0, cfg.max_pairs - 1)], -1)
    info = {"transfers": replace.sum(dtype=jnp.int32), "transfer_src": src_ids.astype(jnp.int32),
            "transfer_proposal": replace & cross.best_proposal}
    return state, info


_transfer_apply_jit = jax.jit(_transfer_apply, static_argnames=("cfg",))


def transfer(state: POETState, cfg: POETConfig, eval_fn: EvalFn) -> tuple[POETState, dict]:
    """Direct (optionally also proposal) transfer; returns (state, info).

    Every active population is scored in every active environment (one ``_cross_score`` call).
    For each environment the best candidate, incumbent included, is found; the pair's population is
    replaced by a whole copy of it only if it scored STRICTLY higher than the incumbent in this same
    evaluation. The pair's ``score`` becomes the score of the population it now holds; ANNECS is
    updated. info: transfers () int32 (how many pairs got a new population), transfer_src (M,) env
    id of the source population (-1: kept), transfer_proposal (M,) bool.
    Jittable (cfg and eval_fn static); called eagerly it runs as two jitted pieces so that the
    expensive scoring compiles once and is shared with ``create_environments`` when
    ``num_children == max_pairs``.
    """
    key, sub = jax.random.split(state.key)
    m = cfg.max_pairs
    cross = _cross_score_jit(sub, state.pop, state.active, state.env, state.active,
                             jnp.arange(m, dtype=jnp.int32), cfg=cfg, eval_fn=eval_fn,
                             proposal=bool(cfg.proposal_transfer))
    return _transfer_apply_jit(state.replace(key=key), cross, cfg=cfg)


# --------------------------------------------------------------------------------------------------
# Environment creation
# --------------------------------------------------------------------------------------------------


class _Children(NamedTuple):
    env: EnvParams  # [N]
    features: jax.Array  # (N, 8)
    parent_slot: jax.Array  # (N,) int32
    valid: jax.Array  # (N,) bool: eligible parent exists and not a duplicate
    n_eligible: jax.Array  # () int32


def _empty_create_info(cfg: POETConfig) -> dict:
    n, a = cfg.num_children, cfg.max_admitted
    return {
        "eligible": jnp.int32(0), "children_valid": jnp.int32(0), "children_passed": jnp.int32(0),
        "admitted": jnp.int32(0), "removed": jnp.int32(0),
        "admitted_ids": jnp.full((a,), -1, jnp.int32), "removed_ids": jnp.full((a,), -1, jnp.int32),
        "child_parent": jnp.full((n,), -1, jnp.int32),
        "child_features": jnp.zeros((n, 8), jnp.float32),
        "child_valid": jnp.zeros((n,), bool), "child_passed": jnp.zeros((n,), bool),
        "child_score": jnp.full((n,), -jnp.inf, jnp.float32),
        "child_novelty": jnp.zeros((n,), jnp.float32),
    }


def _make_children(state: POETState, cfg: POETConfig):
    key, k_par, k_mut, k_eval = jax.random.split(state.key, 4)
    n = cfg.num_children
    eligible = state.active & (state.score > cfg.repro_threshold)
    any_eligible = eligible.any()
    parents = jax.random.categorical(k_par, jnp.where(eligible, 0.0, -jnp.inf), shape=(n,))
    parents = jnp.where(any_eligible, parents, 0).astype(jnp.int32)
    envs = jax.vmap(env_mutation.mutate)(jax.random.split(k_mut, n), _take(state.env, parents))
    feats = terrain.feature_vector(envs)
    dup_archive = jax.vmap(lambda f: novelty.in_archive(f, state.archive, state.archive_mask))(feats)
    close = jnp.all(jnp.abs(feats[:, None, :] - feats[None, :, :]) <= novelty.SAME_ATOL, axis=-1)
    dup_earlier = jnp.any(close & jnp.tril(jnp.ones((n, n), bool), -1), axis=1)
    valid = any_eligible & ~dup_archive & ~dup_earlier
    children = _Children(env=envs, features=feats, parent_slot=parents, valid=valid,
                         n_eligible=eligible.sum(dtype=jnp.int32))
    return state.replace(key=key), children, k_eval


_make_children_jit = jax.jit(_make_children, static_argnames=("cfg",))


def _admit(state: POETState, children: _Children, cross: CrossResult, cfg: POETConfig):
    c_cap, a_max = cfg.archive_capacity, cfg.max_admitted
    gen = state.generation
    child_score = cross.best_score
    passed = children.valid & (child_score > cfg.mc_low) & (child_score < cfg.mc_high)
    nov = jax.vmap(lambda f: novelty.novelty(f, state.archive, state.archive_mask, cfg.novelty_k))(
        children.features)
    order = jnp.argsort(jnp.where(passed, -nov, jnp.inf), stable=True)  # most novel passing first
    parent_ids = state.env_id[children.parent_slot]  # before any slot is overwritten
    admitted_ids, removed_ids = [], []
    s = state
    for a in range(a_max):
        c = order[a]
        do = passed[c] & (s.archive_count < c_cap)
        free = ~s.active
        has_free = free.any()
        slot = jnp.where(has_free, jnp.argmax(free),
                         jnp.argmin(jnp.where(s.active, s.env_id, INT32_MAX))).astype(jnp.int32)
        removing = do & ~has_free
        old_id = s.env_id[slot]
        new_id = s.archive_count
        row = jnp.where(do, new_id, c_cap)  # out of bounds = dropped
        s = s.replace(
            env=_put(s.env, slot, _take(children.env, c), do),
            pop=_put(s.pop, slot, _take(cross.best_pop, c), do),
            active=s.active.at[slot].set(s.active[slot] | do),
            env_id=s.env_id.at[slot].set(jnp.where(do, new_id, old_id)),
            parent_id=s.parent_id.at[slot].set(jnp.where(do, parent_ids[c], s.parent_id[slot])),
            score=s.score.at[slot].set(jnp.where(do, child_score[c], s.score[slot])),
            train_best=s.train_best.at[slot].set(jnp.where(do, -jnp.inf, s.train_best[slot])),
            archive=s.archive.at[row].set(children.features[c], mode="drop"),
            archive_mask=s.archive_mask.at[row].set(True, mode="drop"),
            archive_count=s.archive_count + do.astype(jnp.int32),
            archive_env=jax.tree.map(lambda x, v: x.at[row].set(v, mode="drop"), s.archive_env,
                                     _take(children.env, c)),
            lineage_parent=s.lineage_parent.at[row].set(parent_ids[c], mode="drop"),
            lineage_admitted=s.lineage_admitted.at[row].set(gen, mode="drop"),
            lineage_score=s.lineage_score.at[row].set(child_score[c], mode="drop"),
            lineage_removed=s.lineage_removed.at[jnp.where(removing, old_id, c_cap)].set(
                gen, mode="drop"),
        )
        admitted_ids.append(jnp.where(do, new_id, -1))
        removed_ids.append(jnp.where(removing, old_id, -1))
    s = s.replace(evals_mc=s.evals_mc + cross.evaluations)
    admitted_ids = jnp.stack(admitted_ids).astype(jnp.int32)
    removed_ids = jnp.stack(removed_ids).astype(jnp.int32)
    info = {
        "eligible": children.n_eligible,
        "children_valid": children.valid.sum(dtype=jnp.int32),
        "children_passed": passed.sum(dtype=jnp.int32),
        "admitted": (admitted_ids >= 0).sum(dtype=jnp.int32),
        "removed": (removed_ids >= 0).sum(dtype=jnp.int32),
        "admitted_ids": admitted_ids, "removed_ids": removed_ids,
        "child_parent": jnp.where(children.valid, parent_ids, -1).astype(jnp.int32),
        "child_features": children.features, "child_valid": children.valid,
        "child_passed": passed, "child_score": child_score.astype(jnp.float32),
        "child_novelty": jnp.where(passed, nov, 0.0).astype(jnp.float32),
    }
    return s, info


_admit_jit = jax.jit(_admit, static_argnames=("cfg",))


def create_environments(state: POETState, cfg: POETConfig,
                        eval_fn: EvalFn) -> tuple[POETState, dict]:
    """POET's environment-creation step; returns (state, info).

    1. Eligible parents: active pairs with ``score > repro_threshold``; none -> nothing happens (no
       evaluations).
    2. ``num_children`` children, each a ``env_mutation.mutate`` of a parent drawn uniformly with
       replacement among the eligible.
    3. Children identical (``novelty.in_archive``) to an archived environment, or to an earlier child
       of this batch, are dropped before any evaluation.
    4. Each remaining child is scored by every active population (``score``); it is paired with a
       whole copy of the best-scoring one (first on ties), taken before any admission.
    5. Difficulty criterion: ``mc_low < child score < mc_high`` (strict).
    6. Novelty of each passing child against the archive as it was before this step (k nearest);
       the most novel (ties: lower child index) are admitted, at most ``max_admitted`` and only while
       the archive has room. Each goes into a free slot, or else replaces the oldest active pair
       (smallest env id, which may be the root), whose lineage records its removal generation.
    7. Admitted children are appended to the archive (new env id = archive row).
    info holds per-child arrays (N,) and counts (see ``_empty_create_info``).
    """
    state, children, k_eval = _make_children_jit(state, cfg=cfg)
    cross = _cross_score_jit(k_eval, state.pop, state.active, children.env, children.valid,
                             jnp.full((cfg.num_children,), -1, jnp.int32), cfg=cfg,
                             eval_fn=eval_fn, proposal=False)
    return _admit_jit(state, children, cross, cfg=cfg)


# --------------------------------------------------------------------------------------------------
# One POET generation
# --------------------------------------------------------------------------------------------------


def _summary(state: POETState, stats: ga.GenStats, t_info: dict, c_info: dict, did_transfer,
             did_create, cfg: POETConfig) -> dict:
    act = state.active
    n = act.sum(dtype=jnp.int32)
    oldest = jnp.argmin(jnp.where(act, state.env_id, INT32_MAX))
    m = {
        "generation": state.generation,
        "evaluations": evaluations(state),
        "evals_train": state.evals_train, "evals_transfer": state.evals_transfer,
        "evals_mc": state.evals_mc,
        "active_pairs": n,
        "best_fitness": jnp.max(jnp.where(act, stats.best_fitness, -jnp.inf)),
        "nonfinite": jnp.sum(jnp.where(act, ga.nonfinite_of(stats), 0), dtype=jnp.int32),
        "mean_fitness": ordered_sum(jnp.where(act, stats.mean_fitness, 0.0)) / jnp.maximum(n, 1),
        "diversity": stats.diversity[oldest], "diversity_env_id": state.env_id[oldest],
        "best_score": jnp.max(jnp.where(act, state.score, -jnp.inf)),
        "annecs": state.annecs, "archive_size": state.archive_count,
        "did_transfer": jnp.asarray(did_transfer, bool), "did_create": jnp.asarray(did_create, bool),
        "pair_active": act, "pair_env_id": state.env_id, "pair_parent_id": state.parent_id,
        "pair_score": state.score,
        "pair_train_best": jnp.where(act, stats.best_fitness, -jnp.inf),
        "pair_train_mean": jnp.where(act, stats.mean_fitness, -jnp.inf),
        "pair_diversity": jnp.where(act, stats.diversity, 0.0),
        "pair_features": terrain.feature_vector(state.env),
    }
    m.update(t_info)
    m.update(c_info)
    return m


_summary_jit = jax.jit(_summary, static_argnames=("cfg",))


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _due(g, cfg: POETConfig):
    """(transfer, create) due in the step from generation g (a Python int or a traced array)."""
    return (g > 0) & (g % cfg.transfer_every == 0), (g > 0) & (g % cfg.create_every == 0)


def schedule(generation: int, cfg: POETConfig) -> tuple[bool, bool]:
    """(transfer, create): which of the periodic pieces run in the step from ``generation``."""
    return tuple(bool(v) for v in _due(int(generation), cfg))


def step(state: POETState, cfg: POETConfig, eval_fn: EvalFn,
         dispatch: tuple[bool, bool] | None = None) -> tuple[POETState, dict]:
    """One POET generation (see the module docstring for the order); returns (state, metrics).

    Called with a concrete state it dispatches in Python on ``state.generation`` to separately
    jitted pieces (a creation compiles only when it first happens); under ``jax.jit`` it uses
    ``lax.cond``, unless ``dispatch`` (``schedule(generation, cfg)``, known outside the trace)
    says which pieces run. metrics: a dict of arrays (scalars and per-slot (M,) / (M, 8) arrays,
    plus the transfer and creation info, zeros when they did not happen).
    """
    g = state.generation
    if dispatch is None and not _is_traced(g):
        dispatch = schedule(g, cfg)
    traced = dispatch is None
    do_t, do_c = _due(g, cfg) if traced else (bool(v) for v in dispatch)

    def branch(pred, fn, empty, st):
        if not traced:
            return fn(st) if pred else (st, empty)
        return jax.lax.cond(pred, fn, lambda s: (s, empty), st)

    state, t_info = branch(do_t, lambda s: transfer(s, cfg, eval_fn), _empty_transfer_info(cfg), state)
    state, c_info = branch(do_c, lambda s: create_environments(s, cfg, eval_fn),
                           _empty_create_info(cfg), state)
    state, stats = _train_step_jit(state, cfg=cfg, eval_fn=eval_fn)
    return state, _summary_jit(state, stats, t_info, c_info, do_t, do_c, cfg=cfg)


# --------------------------------------------------------------------------------------------------
# Host-side reporting (JSON-friendly)
# --------------------------------------------------------------------------------------------------


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _env_at(env_np: EnvParams, i: int) -> dict:
    return terrain.describe(jax.tree.map(lambda x: x[i], env_np))


def to_json(state: POETState, metrics: dict) -> dict:
    """One metrics.jsonl record: scalars, evaluations by kind, and per active pair its env params,
    score, training fitness and diversity; creation details when a creation happened."""
    m = jax.tree.map(np.asarray, metrics)
    env_np = jax.tree.map(np.asarray, state.env)
    pairs = []
    for i in np.flatnonzero(m["pair_active"]):
        pairs.append({
            "slot": int(i), "env_id": int(m["pair_env_id"][i]),
            "parent_id": int(m["pair_parent_id"][i]), "env": _env_at(env_np, i),
            "score": _num(m["pair_score"][i]), "train_best": _num(m["pair_train_best"][i]),
            "train_mean": _num(m["pair_train_mean"][i]), "diversity": _num(m["pair_diversity"][i]),
        })
    rec = {
        "generation": int(m["generation"]), "evaluations": int(m["evaluations"]),
        "evaluations_by_kind": {"training": int(m["evals_train"]),
                                "transfer": int(m["evals_transfer"]), "mc": int(m["evals_mc"])},
        "active_pairs": int(m["active_pairs"]), "best_fitness": _num(m["best_fitness"]),
        "mean_fitness": _num(m["mean_fitness"]), "diversity": _num(m["diversity"]),
        "diversity_env_id": int(m["diversity_env_id"]), "best_score": _num(m["best_score"]),
        "annecs": int(m["annecs"]), "archive_size": int(m["archive_size"]),
        "transfer": bool(m["did_transfer"]), "create": bool(m["did_create"]), "pairs": pairs,
    }
    if rec["transfer"]:
        rec["transfers"] = int(m["transfers"])
    if rec["create"]:
        rec["creation"] = {
            "eligible": int(m["eligible"]), "children_valid": int(m["children_valid"]),
            "children_passed": int(m["children_passed"]), "admitted": int(m["admitted"]),
            "removed": int(m["removed"]),
            "admitted_ids": [int(v) for v in m["admitted_ids"] if v >= 0],
            "removed_ids": [int(v) for v in m["removed_ids"] if v >= 0],
            "children": [{"parent_id": int(m["child_parent"][c]),
                          "features": [float(v) for v in m["child_features"][c]],
                          "score": _num(m["child_score"][c]), "passed": bool(m["child_passed"][c]),
                          "novelty": _num(m["child_novelty"][c])}
                         for c in np.flatnonzero(m["child_valid"])],
        }
    return rec


def lineage(state: POETState) -> dict:
    """The environment lineage (lineage.json): every admitted environment with its parent,
    generation admitted / removed / first solved (None: never), admission score and parameters."""
    s = jax.tree.map(np.asarray, state)
    envs = []
    for i in range(int(s.archive_count)):
        def opt(v):
            return None if v < 0 else int(v)
        envs.append({"env_id": i, "parent_id": opt(s.lineage_parent[i]),
                     "admitted": int(s.lineage_admitted[i]), "removed": opt(s.lineage_removed[i]),
                     "solved": opt(s.lineage_solved[i]), "admission_score": _num(s.lineage_score[i]),
                     "env": _env_at(s.archive_env, i)})
    return {"method": "poet", "generation": int(s.generation), "annecs": int(s.annecs),
            "active_env_ids": [int(v) for v in s.env_id[s.active]], "environments": envs}


def final_arrays(state: POETState) -> dict:
    """Arrays of the active pairs for final_population.npz (pairs in slot order)."""
    s = jax.tree.map(np.asarray, state)
    a = s.active
    return {"env_id": s.env_id[a], "parent_id": s.parent_id[a], "score": s.score[a],
            "env_features": np.asarray(terrain.feature_vector(state.env))[a],
            "weights": s.pop.weights[a], "legs": s.pop.legs[a], "fitness": s.pop.fitness[a]}


def progress(metrics: dict) -> str:
    """Method-specific fragment of the runner's progress line."""
    return (f"best score {float(metrics['best_score']):.2f} | archive {int(metrics['archive_size'])}"
            + (" | transfer" if bool(metrics["did_transfer"]) else "")
            + (f" | created {int(metrics['admitted'])}" if bool(metrics["did_create"]) else ""))
