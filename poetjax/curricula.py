"""The hand-made curricula of the paper (§3.2, docs/spec.md §6): Static and RRI.

Both evolve ONE agent-population with the same GA as POET (``ga.generation``) and count evaluations
the same way (2P per generation); with ``optimizer="es"`` they train one ES agent (OpenAI-ES on the
controller, fixed body, ``poetjax.es``; 2K + 1 evaluations per generation) instead, exactly as POET
would (``poetjax.optimizers``). They share POET's protocol so one runner drives all three methods::

    Method.Config            frozen, hashable config dataclass (``ga`` and ``budget`` fields;
                             ``budget``: an optional evaluation cap, None by default)
    Method.init(key, cfg)    -> state pytree
    Method.step(state, cfg, eval_fn) -> (state, metrics: dict of arrays)
    Method.evaluations(state) -> () int32
    Method.to_json / lineage / final_arrays / progress   host-side reporting for the runner

``Static``: one flat environment, forever.

``RRI`` (round-robin incremental): five environments in the order flat, pits, roughness, stumps,
stairs, each with a single feature at its first-appearance value (pits [0.1, 0.8]; stumps
[0.1, 0.4]; stairs [0.1, 0.4] with 2 steps; roughness has no first-appearance value in the paper,
poetjax uses ``RRIConfig.roughness_first`` = 0.6, one maximal roughness mutation step above flat).
The population trains ``block`` (5) generations in each, cycling: generation g (0-based) trains in
environment ``(g // block) % 5``. After every generation in one of the four feature environments, if
the best individual's fitness that generation (``GenStats.best_fitness``: the best survivor, which is
also the best of every individual evaluated that generation, since crowding keeps the fitter of
each competition; with ES: the mean's fitness that generation) is ``>= harden_threshold`` (150),
that environment is hardened by one upward mutation step of its feature (``env_mutation.harden``):
pits +0.4 on both bounds, roughness ``+U(0, 0.6)``, stumps +0.2 on both bounds, stairs either +0.2
on both height bounds or +1 step (1/2 each), clipped to the bounds. So an environment can harden up to ``block`` times in one visit.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from poetjax.checks import check_budget, field_error, is_int as _is_int
from poetjax.checks import is_real as _is_real
from poetjax.jsonable import finite_or_none as _num

from poetjax import env_mutation, ga, optimizers, terrain
from poetjax.es import ESConfig
from poetjax.ga import EvalFn, GAConfig
from poetjax.terrain import EnvParams

RRI_ENV_NAMES = ("flat", "pits", "roughness", "stumps", "stairs")


def _check_common(name, cfg):
    bad = field_error(cfg, name)

    if not isinstance(cfg.ga, GAConfig):
        bad("ga", "a poetjax.ga.GAConfig")
    optimizers.check(cfg.optimizer, cfg, name)
    check_budget(bad, cfg.budget)
    return bad


def _evaluations(state) -> jax.Array:
    return state.evals_train


# --------------------------------------------------------------------------------------------------
# Static
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class StaticConfig:
    """Static curriculum: the GA (or ES, ``optimizer="es"``) on one flat environment; ``budget``: an
    optional cap on its evaluations (``None``: none, the runner's ``--generations`` governs)."""

    budget: int | None = None
    ga: GAConfig = dataclasses.field(default_factory=GAConfig)
    optimizer: str = "ga"
    es: ESConfig = dataclasses.field(default_factory=ESConfig)

    def __post_init__(self):
        _check_common("StaticConfig", self)


@flax.struct.dataclass
class StaticState:
    """env: the flat EnvParams (unbatched); pop: ga.Population (P individuals; ES: an es.ESState);
    generation, evals_train () int32; key (2,) uint32."""

    env: EnvParams
    pop: ga.Population
    generation: jax.Array
    evals_train: jax.Array
    key: jax.Array


def _fresh_population(key: jax.Array, cfg):
    """(the optimiser's initial population, the state's key) of a one-population curriculum."""
    k_pop, k_state = jax.random.split(key)
    opt, ocfg = optimizers.of(cfg)
    return opt.init(k_pop, ocfg), k_state


def _fresh_state(state_cls, key: jax.Array, cfg, **environments):
    """Generation 0 of a curriculum: a fresh population (``_fresh_population``), zero counters and
    the method's own environment fields."""
    pop, k_state = _fresh_population(key, cfg)
    return state_cls(pop=pop, generation=jnp.int32(0), evals_train=jnp.int32(0), key=k_state,
                     **environments)


def _population_arrays(pop) -> dict:
    """final_population.npz's weights (P, 2720), legs (P, 8) and fitness (P,) of ``pop``."""
    p = jax.tree.map(np.asarray, pop)
    return {"weights": p.weights, "legs": p.legs, "fitness": p.fitness}


def _generation_metrics(state, stats, extra=None) -> dict:
    """The per-generation metrics of a one-population curriculum; ``extra`` entries (method-specific)
    follow ``active_pairs``."""
    return {"generation": state.generation, "evaluations": state.evals_train,
            "evals_train": state.evals_train, "active_pairs": jnp.int32(1), **(extra or {}),
            "best_fitness": stats.best_fitness, "mean_fitness": stats.mean_fitness,
            "median_fitness": stats.median_fitness, "diversity": stats.diversity,
            "nonfinite": ga.nonfinite_of(stats), "best_legs": stats.best_legs,
            "fresh_best": jnp.asarray(stats.fresh_best, jnp.float32),
            "env_steps": jnp.asarray(stats.env_steps, jnp.int32)}


def _static_step(state: StaticState, cfg: StaticConfig, eval_fn: EvalFn):
    key, sub = jax.random.split(state.key)
    opt, ocfg = optimizers.of(cfg)
    pop, stats = opt.generation(sub, state.pop, state.env, ocfg, eval_fn)
    state = state.replace(pop=pop, generation=state.generation + 1,
                          evals_train=state.evals_train + stats.evaluations, key=key)
    return state, _generation_metrics(state, stats)


def _record(m: dict, pairs: list, **extra) -> dict:
    """One metrics.jsonl record of a one-environment curriculum (host arrays ``m``): the counters,
    ``extra`` (RRI's environment fields), the population's scores and diversity, then ``pairs``."""
    return {"generation": int(m["generation"]), "evaluations": int(m["evaluations"]),
            "evaluations_by_kind": {"training": int(m["evals_train"]), "transfer": 0, "mc": 0},
            "active_pairs": 1, **extra, "best_fitness": _num(m["best_fitness"]),
            "mean_fitness": _num(m["mean_fitness"]), "median_fitness": _num(m["median_fitness"]),
            "fresh_best": _num(m["fresh_best"]), "env_steps": int(m["env_steps"]),
            "diversity": _num(m["diversity"]), "annecs": 0,
            "best_legs": [float(v) for v in m["best_legs"]], "pairs": pairs}


_static_step_jit = jax.jit(_static_step, static_argnames=("cfg", "eval_fn"))


class _Curriculum:
    """What the two hand-made curricula share in the method protocol: a step is one jitted GA
    generation (the subclass's ``_step_jit``, cfg and eval_fn static) costing ``_evaluations``."""

    _step_jit: Callable
    evaluations = staticmethod(_evaluations)

    @classmethod
    def step(cls, state, cfg, eval_fn: EvalFn):
        """One generation of the curriculum (see the subclass); jittable (cfg, eval_fn static)."""
        return cls._step_jit(state, cfg=cfg, eval_fn=eval_fn)


class Static(_Curriculum):
    """Namespace implementing the method protocol for the Static curriculum: one GA generation on
    the flat environment per step."""

    name = "static"
    Config = StaticConfig
    _step_jit = staticmethod(_static_step_jit)

    @staticmethod
    def init(key: jax.Array, cfg: StaticConfig) -> StaticState:
        return _fresh_state(StaticState, key, cfg, env=terrain.flat())

    @staticmethod
    def to_json(state: StaticState, metrics: dict) -> dict:
        m = jax.tree.map(np.asarray, metrics)
        return _record(m, [{"env": terrain.describe(state.env), "train_best": _num(m["best_fitness"]),
                            "diversity": _num(m["diversity"])}])

    @staticmethod
    def lineage(state: StaticState) -> dict:
        return {"method": "static", "generation": int(state.generation),
                "environments": [{"name": "flat", "env": terrain.describe(state.env)}]}

    @staticmethod
    def final_arrays(state: StaticState) -> dict:
        return {**_population_arrays(state.pop),
                "env_features": np.asarray(terrain.feature_vector(state.env))}

    @staticmethod
    def progress(metrics: dict) -> str:
        return f"diversity {float(metrics['diversity']):.2f}"


# --------------------------------------------------------------------------------------------------
# RRI
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RRIConfig:
    """Round-robin incremental curriculum (see the module docstring); ``budget`` as Static's."""

    budget: int | None = None
    block: int = 5
    harden_threshold: float = 150.0
    roughness_first: float = 0.6
    ga: GAConfig = dataclasses.field(default_factory=GAConfig)
    optimizer: str = "ga"
    es: ESConfig = dataclasses.field(default_factory=ESConfig)

    def __post_init__(self):
        bad = _check_common("RRIConfig", self)
        if not _is_int(self.block) or self.block < 1:
            bad("block", "an int >= 1")
        if not _is_real(self.harden_threshold):
            bad("harden_threshold", "a finite number")
        lo, hi = terrain.ROUGHNESS_BOUNDS
        if not (isinstance(self.roughness_first, (int, float, np.integer, np.floating))
                and lo < float(self.roughness_first) <= hi):
            bad("roughness_first", f"a number in ({lo}, {hi}]")


@flax.struct.dataclass
class RRIState:
    """envs [5] EnvParams (flat, pits, roughness, stumps, stairs); pop: ga.Population (ES:
    es.ESState); hardenings (5,) int32 (times each environment was hardened); generation, evals_train () int32;
    key (2,) uint32."""

    envs: EnvParams
    pop: ga.Population
    hardenings: jax.Array
    generation: jax.Array
    evals_train: jax.Array
    key: jax.Array


def rri_environments(cfg: RRIConfig) -> EnvParams:
    """The five initial RRI environments, batched [5], in RRI order."""
    return terrain.stack([
        terrain.flat(),
        terrain.make(pit_gap=terrain.PIT_FIRST),
        terrain.make(roughness=cfg.roughness_first),
        terrain.make(stump_height=terrain.STUMP_FIRST),
        terrain.make(stair_height=terrain.STAIR_FIRST, stair_steps=terrain.STAIR_STEPS_FIRST),
    ])


def _rri_step(state: RRIState, cfg: RRIConfig, eval_fn: EvalFn):
    key, k_gen, k_hard, k_pick = jax.random.split(state.key, 4)
    idx = (state.generation // cfg.block) % 5
    env = jax.tree.map(lambda x: x[idx], state.envs)
    opt, ocfg = optimizers.of(cfg)
    pop, stats = opt.generation(k_gen, state.pop, env, ocfg, eval_fn)
    harden = (idx > 0) & (stats.best_fitness >= cfg.harden_threshold)
    stair_feature = jnp.where(jax.random.bernoulli(k_pick), env_mutation.STAIR_HEIGHT,
                              env_mutation.STAIR_STEPS)
    feature = jnp.array([env_mutation.ROUGHNESS, env_mutation.PIT, env_mutation.ROUGHNESS,
                         env_mutation.STUMP, 0], jnp.int32)[idx]
    feature = jnp.where(idx == 4, stair_feature, feature)
    hard_env = env_mutation.harden(k_hard, env, feature)
    envs = jax.tree.map(lambda x, v: x.at[idx].set(jnp.where(harden, v, x[idx])), state.envs,
                        hard_env)
    state = state.replace(envs=envs, pop=pop, generation=state.generation + 1,
                          hardenings=state.hardenings.at[idx].add(harden.astype(jnp.int32)),
                          evals_train=state.evals_train + stats.evaluations, key=key)
    return state, _generation_metrics(state, stats, {
        "env_index": idx.astype(jnp.int32), "hardened": harden,
        "hardenings": state.hardenings, "env_features": terrain.feature_vector(envs)})


_rri_step_jit = jax.jit(_rri_step, static_argnames=("cfg", "eval_fn"))


class RRI(_Curriculum):
    """Namespace implementing the method protocol for the RRI curriculum: one GA generation in the
    current environment per step, then hardening."""

    name = "rri"
    Config = RRIConfig
    _step_jit = staticmethod(_rri_step_jit)

    @staticmethod
    def init(key: jax.Array, cfg: RRIConfig) -> RRIState:
        return _fresh_state(RRIState, key, cfg, envs=rri_environments(cfg),
                            hardenings=jnp.zeros((5,), jnp.int32))

    @staticmethod
    def to_json(state: RRIState, metrics: dict) -> dict:
        m = jax.tree.map(np.asarray, metrics)
        envs = jax.tree.map(np.asarray, state.envs)
        i = int(m["env_index"])
        pairs = [{"env": terrain.describe(jax.tree.map(lambda x: x[i], envs)),
                  "env_name": RRI_ENV_NAMES[i], "train_best": _num(m["best_fitness"]),
                  "diversity": _num(m["diversity"])}]
        return {**_record(m, pairs, env_index=i, env_name=RRI_ENV_NAMES[i],
                          hardened=bool(m["hardened"]),
                          hardenings=[int(v) for v in m["hardenings"]]),
                "environments": [terrain.describe(jax.tree.map(lambda x: x[j], envs))
                                 for j in range(5)]}

    @staticmethod
    def lineage(state: RRIState) -> dict:
        envs = jax.tree.map(np.asarray, state.envs)
        return {"method": "rri", "generation": int(state.generation),
                "environments": [{"name": RRI_ENV_NAMES[j], "hardenings": int(state.hardenings[j]),
                                  "env": terrain.describe(jax.tree.map(lambda x: x[j], envs))}
                                 for j in range(5)]}

    @staticmethod
    def final_arrays(state: RRIState) -> dict:
        return {**_population_arrays(state.pop),
                "env_features": np.asarray(terrain.feature_vector(state.envs)),
                "hardenings": np.asarray(state.hardenings)}

    @staticmethod
    def progress(metrics: dict) -> str:
        i = int(metrics["env_index"])
        return (f"env {RRI_ENV_NAMES[i]} | hardenings {int(np.sum(metrics['hardenings']))} "
                f"| diversity {float(metrics['diversity']):.2f}")
