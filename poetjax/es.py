"""OpenAI-ES on the controller with a fixed body: the agent optimiser of the original POET.

Wang et al. (2019, "Paired Open-Ended Trailblazer", arXiv:1901.01753) optimise each pair's controller
with an evolution strategy (Salimans et al. 2017) and never change the body. This module is that
optimiser for the 24-40-40-4 network of ``poetjax.policy``, with the same interface as
``ga.generation`` (see ``poetjax.optimizers``), so POET, Static and RRI can run either one::

    state = ESState(weights (1, 2720) the mean theta, legs (1, 8) the fixed body,
                    fitness (1,), opt_state (optax), step ())

The state has a population axis of size 1 (the mean is the one agent that is kept), so code that
reads ``pop.weights`` / ``pop.legs`` / ``pop.fitness`` of a ``ga.Population`` (final arrays, the
morphology history, analysis) reads an ES state unchanged.

One generation (``generation``), with K = ``antithetic_pairs`` and sigma_t, lr_t the decayed values::

    eps ~ N(0, I) (K, 2720); offsets = [sigma_t eps, -(sigma_t eps)]   (2K antithetic perturbations)
    ONE eval_fn call on the 2K + 1 rows [theta + offsets; theta]       (the last row: the mean)
    r = centred ranks of the 2K perturbation fitnesses, in [-0.5, 0.5], summing to 0
    g = sum_k (r_k+ - r_k-) eps_k / (K sigma_t)                        (the ascent direction)
    theta <- theta + adam(-g + weight_decay * theta)  (optax: add_decayed_weights, then adam(lr_t))

It costs 2K + 1 evaluations (one evaluation = one multi-rollout fitness, the same ``eval_fn`` and
rollouts as the GA). The mean is evaluated in the same call as its perturbations (one batched
episode program, not two; on a CPU each distinct episode program costs ~35 s to compile), so the
mean's fitness reported for a generation is that of the theta the perturbations were drawn around,
i.e. *before* that generation's update (Wang et al. evaluate it after; a lag of one step).

Defaults, from the original POET code (``uber-research/poet``: ``run_poet_local.sh``, ``master.py``,
``poet_distributed/es.py`` and ``optimizers.py``) and the paper: 512 perturbations (K = 256
antithetic pairs), sigma 0.1 decayed x0.999 per step down to 0.01, learning rate 0.01 decayed
x0.9999 per step down to 0.001, L2 coefficient 0.01 added to the gradient before Adam (POET's
``-grads + l2_coeff * theta``, coupled, not AdamW), Adam b1 0.9, b2 0.999, eps 1e-8 (POET's Adam,
which places eps slightly differently from optax: negligible), gradient divided by K and by sigma
(``normalize_grads_by_noise_std``), centred ranks over all 2K returns, initial theta
N(0, 0.1^2) (``get_random_model_params``), weights not clipped. The mean is evaluated with
``GAConfig.rollouts`` (4) rollouts, where POET used 5 episodes. When POET copies a controller into
another pair (transfer, or a new environment) the optimiser is reset (Adam moments, sigma and
learning-rate decay), as POET's ``set_theta(reset_optimizer=True)``; see ``reset``.

Everything is pure and jittable (``cfg`` and ``eval_fn`` static) and vmappable over a leading pair
axis of ``(key, state, env_params)``. NaN fitness counts as -inf (ranked last).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

import optax
from poetjax.checks import each, field_error, int_at_least, real_in

from poetjax import morphology, policy
from poetjax.ga import EvalFn, GenStats, eval_with_nonfinite
from poetjax.ordered import ordered_mean
from poetjax.variation import clean_fitness

Schedule = Callable[[jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class ESConfig:
    """ES hyper-parameters (POET defaults, see the module docstring). Frozen and hashable.

    ``legs``: the fixed body, 8 leg sizes in pixels (``None``: ``morphology.DEFAULT_LEGS``); a list
    (as read back from config.json) is stored as a tuple. ``sigma_decay`` / ``lr_decay`` = 1 turn the
    decays off.
    """

    antithetic_pairs: int = 256
    """K: 2K = 512 perturbations per step, drawn in antithetic pairs (+eps, -eps)."""
    sigma: float = 0.1
    """Initial perturbation scale (standard deviation of eps)."""
    sigma_decay: float = 0.999
    """sigma is multiplied by this after every step, down to ``sigma_limit``."""
    sigma_limit: float = 0.01
    learning_rate: float = 0.01
    """Adam's initial step size; multiplied by ``lr_decay`` every step, down to ``lr_limit``."""
    lr_decay: float = 0.9999
    lr_limit: float = 0.001
    weight_decay: float = 0.01
    """POET's l2_coeff: ``weight_decay * theta`` is added to the gradient before Adam."""
    init_std: float = 0.1
    """The initial theta ~ N(0, init_std^2)."""
    legs: tuple | None = None
    reset_on_transfer: bool = True
    """A transferred theta starts a fresh Adam state and schedule step (POET's behaviour)."""

    def __post_init__(self):
        bad = field_error(self)

        each(self, bad, ("antithetic_pairs",), int_at_least(1), "an int >= 1")
        each(self, bad, ("sigma", "learning_rate"), real_in(0.0, lo_open=True), "a finite float > 0")
        for field, top in (("sigma_limit", "sigma"), ("lr_limit", "learning_rate")):
            if not real_in(0.0, float(getattr(self, top)))(getattr(self, field)):
                bad(field, f"a float in [0, {top} = {getattr(self, top)}]")
        each(self, bad, ("sigma_decay", "lr_decay"), real_in(0.0, 1.0, lo_open=True),
             "a float in (0, 1]")
        each(self, bad, ("weight_decay", "init_std"), real_in(0.0), "a finite float >= 0")
        if not isinstance(self.reset_on_transfer, (bool, np.bool_)):
            bad("reset_on_transfer", "a bool")
        if self.legs is not None:
            try:
                legs = morphology.validate(self.legs)
            except (ValueError, TypeError) as e:
                raise ValueError(f"ESConfig.legs = {self.legs!r} is invalid: {e}") from None
            if legs.shape != (morphology.NUM_LEG_PARAMS,):
                bad("legs", "None or 8 leg sizes")
            object.__setattr__(self, "legs", tuple(float(v) for v in legs))

    @property
    def population(self) -> int:
        """Perturbations per step (2K)."""
        return 2 * self.antithetic_pairs

    @property
    def body(self) -> np.ndarray:
        """The fixed legs (8,) float32."""
        return (morphology.DEFAULT_LEGS if self.legs is None
                else np.asarray(self.legs, np.float32)).astype(np.float32)


@flax.struct.dataclass
class ESState:
    """One ES agent. A population axis of size 1 makes it read like a ``ga.Population``.

    weights (1, 2720) float32 the mean theta; legs (1, 8) float32 the fixed body; fitness (1,)
    float32 the mean's fitness in the last generation (before that generation's update; -inf: not
    evaluated yet); opt_state: the optax state of ``optimizer(cfg)`` over ``weights``; step () int32
    updates since the last (re)set (drives the sigma decay).
    """

    weights: jax.Array
    legs: jax.Array
    fitness: jax.Array
    opt_state: Any
    step: jax.Array

    @property
    def size(self) -> int:
        return self.fitness.shape[-1]


# --------------------------------------------------------------------------------------------------
# Pieces
# --------------------------------------------------------------------------------------------------


def centered_ranks(x: jax.Array) -> jax.Array:
    """Centred ranks (n,) float32 of x (n,): rank / (n - 1) - 0.5, so in [-0.5, 0.5], summing to 0.

    The lowest value gets -0.5, the highest +0.5 (Salimans et al. 2017); ties are ranked in index
    order (a stable sort), NaN counts as -inf. n = 1 gives 0.
    """
    x = clean_fitness(x)
    n = x.shape[0]
    if n < 2:
        return jnp.zeros((n,), jnp.float32)
    ranks = jnp.zeros((n,), jnp.float32).at[jnp.argsort(x, stable=True)].set(
        jnp.arange(n, dtype=jnp.float32))
    # (2 rank - (n - 1)) / (2 (n - 1)): the integers are exact and the ranks r and n - 1 - r give
    # exact negatives, so the result is symmetric (sums to 0) and the clip only absorbs rounding
    # of the division (XLA may multiply by a reciprocal).
    return jnp.clip((2.0 * ranks - (n - 1)) / (2.0 * (n - 1)), -0.5, 0.5)


def antithetic(key: jax.Array, k: int, sigma, dim: int = policy.NUM_WEIGHTS):
    """K antithetic pairs: (eps (K, dim) ~ N(0, I), offsets (2K, dim)).

    ``offsets[:K] = sigma * eps`` and ``offsets[K:] = -offsets[:K]`` exactly (float negation is
    exact), so perturbation ``k`` and ``K + k`` are mirror images around the mean.
    """
    eps = jax.random.normal(key, (k, dim), jnp.float32)
    pos = jnp.asarray(sigma, jnp.float32) * eps
    return eps, jnp.concatenate([pos, -pos], axis=0)


def gradient(eps: jax.Array, fitness: jax.Array, sigma) -> jax.Array:
    """The ES ascent direction (dim,) from unit noise eps (K, dim) and the fitness (2K,) of
    ``[mean + sigma eps, mean - sigma eps]``: ``sum_k (r_k+ - r_k-) eps_k / (K sigma)`` with r the
    centred ranks of all 2K fitnesses (POET's ``compute_grads`` with normalize_grads_by_noise_std)."""
    k = eps.shape[0]
    r = centered_ranks(fitness)
    return (r[:k] - r[k:]) @ eps / (k * jnp.asarray(sigma, jnp.float32))


def sigma_at(cfg: ESConfig, step) -> jax.Array:
    """sigma after ``step`` updates: max(sigma * sigma_decay^step, sigma_limit)."""
    return jnp.maximum(cfg.sigma * jnp.power(jnp.float32(cfg.sigma_decay), step),
                       cfg.sigma_limit).astype(jnp.float32)


def learning_rate_at(cfg: ESConfig, step) -> jax.Array:
    """Learning rate of update ``step`` (0-based): max(lr * lr_decay^step, lr_limit)."""
    return jnp.maximum(cfg.learning_rate * jnp.power(jnp.float32(cfg.lr_decay), step),
                       cfg.lr_limit).astype(jnp.float32)


def optimizer(cfg: ESConfig) -> optax.GradientTransformation:
    """``add_decayed_weights(weight_decay)`` then ``adam(lr schedule)``: minimises, so it is fed
    the negated ascent direction."""
    lr = (cfg.learning_rate if cfg.lr_decay == 1.0
          else functools.partial(learning_rate_at, cfg))
    return optax.chain(optax.add_decayed_weights(cfg.weight_decay), optax.adam(lr))


# --------------------------------------------------------------------------------------------------
# The optimiser protocol (see poetjax.optimizers)
# --------------------------------------------------------------------------------------------------


def _state(weights: jax.Array, cfg: ESConfig) -> ESState:
    weights = jnp.asarray(weights, jnp.float32).reshape(1, policy.NUM_WEIGHTS)
    return ESState(weights=weights, legs=jnp.asarray(cfg.body)[None, :],
                   fitness=jnp.full((1,), -jnp.inf, jnp.float32),
                   opt_state=optimizer(cfg).init(weights), step=jnp.int32(0))


def init(key: jax.Array, cfg: ESConfig) -> ESState:
    """A fresh agent: theta ~ N(0, init_std^2), the config's fixed legs, a fresh optax state."""
    return _state(cfg.init_std * jax.random.normal(key, (policy.NUM_WEIGHTS,), jnp.float32), cfg)


def from_weights(weights: jax.Array, cfg: ESConfig) -> ESState:
    """An agent with the given mean weights (2720,) and a fresh optimiser."""
    return _state(weights, cfg)


def pad(cfg: ESConfig) -> ESState:
    """The padding agent of unused POET slots: all-zero weights."""
    return _state(jnp.zeros((policy.NUM_WEIGHTS,), jnp.float32), cfg)


def reset(state: ESState, cfg: ESConfig) -> ESState:
    """``state`` with a fresh optimiser (Adam moments, sigma and learning-rate decay restart) when
    ``cfg.reset_on_transfer``; weights, legs and fitness kept. POET calls it on a copied agent."""
    if not cfg.reset_on_transfer:
        return state
    return state.replace(opt_state=optimizer(cfg).init(state.weights), step=jnp.zeros_like(state.step))


def generation(key: jax.Array, state: ESState, env_params: Any, cfg: ESConfig,
               eval_fn: EvalFn) -> tuple[ESState, GenStats]:
    """One ES step; returns (state, GenStats). Spends 2K + 1 evaluations in ONE ``eval_fn`` call.

    GenStats: best_fitness = the mean's fitness (the agent kept; evaluated before this update),
    best_weights its weights; mean_fitness / median_fitness of the 2K perturbations; diversity 0
    (one fixed body); best_legs the body; evaluations 2K + 1.
    """
    if state.weights.shape[-2:] != (1, policy.NUM_WEIGHTS):
        raise ValueError(f"ES state weights have shape {state.weights.shape}, expected (1, 2720)")
    k = cfg.antithetic_pairs
    k_noise, k_eval = jax.random.split(key)
    sigma = sigma_at(cfg, state.step)
    theta = state.weights[0]
    eps, offsets = antithetic(k_noise, k, sigma)
    rows = jnp.concatenate([theta[None, :] + offsets, theta[None, :]], axis=0)  # (2K + 1, W)
    legs = jnp.broadcast_to(state.legs[0], (2 * k + 1, morphology.NUM_LEG_PARAMS))
    fitness, nonfinite, _ = eval_with_nonfinite(k_eval, rows, legs, env_params, eval_fn)
    f = clean_fitness(fitness)
    f_pert, f_mean = f[:2 * k], f[2 * k]

    ascent = gradient(eps, f_pert, sigma)
    updates, opt_state = optimizer(cfg).update(-ascent[None, :], state.opt_state, state.weights)
    new = state.replace(weights=optax.apply_updates(state.weights, updates),
                        fitness=f_mean[None], opt_state=opt_state, step=state.step + 1)
    stats = GenStats(best_fitness=f_mean, mean_fitness=ordered_mean(f_pert),
                     median_fitness=jnp.median(f_pert), diversity=jnp.float32(0.0),
                     evaluations=jnp.int32(2 * k + 1), best_legs=state.legs[0], best_weights=theta,
                     nonfinite=nonfinite)
    return new, stats


def score(key: jax.Array, state: ESState, env_params: Any, eval_fn: EvalFn,
          top_k: int | None = None) -> tuple[jax.Array, jax.Array]:
    """The agent's score in an environment: (the mean's fresh fitness (), 1 evaluation).

    One ``eval_fn`` row: the mean's multi-rollout (4 by default) fitness; NaN counts as -inf.
    ``top_k`` is accepted for the GA's signature and ignored.
    """
    del top_k
    f = clean_fitness(eval_fn(key, state.weights, state.legs, env_params))
    return f[0], jnp.int32(1)


def evaluations_per_generation(cfg: ESConfig) -> int:
    return 2 * cfg.antithetic_pairs + 1


def evaluations_per_score(cfg: ESConfig, top_k: int | None = None) -> int:
    return 1


def make_generation(cfg: ESConfig, eval_fn: EvalFn):
    """A jitted ``(key, state, env_params) -> (state, stats)`` for this config and eval_fn."""
    return jax.jit(functools.partial(generation, cfg=cfg, eval_fn=eval_fn))
