"""The genetic algorithm that evolves one agent-population (docs/spec.md §4, paper §3.1).

evosax-like: a frozen, hashable ``GAConfig`` (pass it as a static argument), a ``Population`` pytree
with a leading population axis, and pure, jittable functions that take explicit ``jax.random`` keys
(every key is split, never reused). One generation::

    re-evaluate the population (fitness is noisy; the stored fitness is replaced)
    -> P tournaments of size 5 (distinct members within a tournament, with replacement across them)
    -> shuffle the winners into P/2 parent pairs -> uniform crossover (child 2 = the complement)
    -> mutation (replacement, then modification, then clipping; the operators: poetjax.variation)
    -> evaluate the P children with ONE ``eval_fn`` call
    -> survivor selection by deterministic crowding (or restricted tournament replacement)

A generation spends ``2 * P`` evaluations (one evaluation = one individual's multi-rollout fitness).
``generation`` is jittable (``cfg`` and ``eval_fn`` static) and vmappable over a leading pair axis of
``(key, pop, env_params)``, so POET trains all its pairs with one vmapped call.

Fitness values that are NaN (e.g. a simulation that blew up) are stored as ``-inf``: they never win a
tournament and never survive a comparison. ``GenStats.nonfinite`` counts the generation's non-finite
events: episodes whose physics went NaN/inf (reported by ``eval_fn.with_nonfinite`` when the eval_fn
has it, as ``evaluate.make_eval_fn``'s does; those episodes end with the fall penalty, so their
fitness stays finite) plus non-finite fitness values.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from poetjax.checks import each, field_error, int_at_least, real_in
from poetjax.checks import is_int as _is_int, is_real as _is_real

from poetjax import morphology, policy, variation
from poetjax.ordered import ordered_mean, ordered_sum
from poetjax.variation import clean_fitness, sample_distinct

EvalFn = Callable[[jax.Array, jax.Array, jax.Array, Any], jax.Array]
"""``eval_fn(key, weights (P, 2720), legs (P, 8), env_params) -> fitness (P,) float32``.

Costs P evaluations; must be pure and vmappable (POET vmaps it over pairs). Optionally it has an
attribute ``with_nonfinite``: the same call returning ``(fitness (P,), nonfinite (P,) int32)``, the
number of each individual's episodes whose physics became non-finite (``evaluate.make_eval_fn``).
"""

CROWDING_METHODS = ("deterministic", "rtr")


# --------------------------------------------------------------------------------------------------
# Configuration and state
# --------------------------------------------------------------------------------------------------


# POET scores a population by its best individual's mean over 4 fresh rollouts (docs/spec.md §5);
# a GA of fewer rollouts per evaluation scores its best going in on at least this many
# (``generation``, ``GAConfig.fresh_copies``)
FRESH_ROLLOUTS = 4


@dataclasses.dataclass(frozen=True)
class GAConfig:
    """GA hyper-parameters (paper defaults). Frozen and hashable: pass it as a static jit argument.

    ``rtr_window`` is only used (and only checked against ``pop_size``) when ``crowding == "rtr"``,
    so that small test populations need not shrink it.
    """

    pop_size: int = 192
    rollouts: int = 4  # rollouts per evaluation (used by the eval_fn builder, recorded here)
    tournament_size: int = 5
    replace_rate: float = 0.0075
    modify_rate: float = 0.075
    weight_offset: float = 0.2  # modification offset U(-x, x) for weights
    leg_offset_frac: float = 0.16  # modification offset for legs: this fraction of (HIGH - LOW)
    init_bound: float = policy.INIT_BOUND  # weights initialised (and redrawn) U(-b, b); paper 1
    crowding: str = "deterministic"  # or "rtr" (restricted tournament replacement)
    rtr_window: int = 20

    def __post_init__(self):
        bad = field_error(self)

        if not _is_int(self.pop_size) or self.pop_size < 2 or self.pop_size % 2:
            bad("pop_size", "an even int >= 2")
        each(self, bad, ("rollouts",), int_at_least(1), "an int >= 1")
        if not _is_int(self.tournament_size) or not 1 <= self.tournament_size <= self.pop_size:
            bad("tournament_size", f"an int in [1, pop_size={self.pop_size}]")
        each(self, bad, ("replace_rate", "modify_rate"), real_in(0.0, 1.0), "a float in [0, 1]")
        if not _is_real(self.weight_offset) or float(self.weight_offset) < 0.0:
            bad("weight_offset", "a finite float >= 0")
        if not _is_real(self.init_bound) or not 0.0 < float(self.init_bound) <= policy.WEIGHT_BOUND:
            bad("init_bound", f"a float in (0, {policy.WEIGHT_BOUND:g}]")
        if not _is_real(self.leg_offset_frac) or not 0.0 <= float(self.leg_offset_frac) <= 1.0:
            bad("leg_offset_frac", "a float in [0, 1]")
        if self.crowding not in CROWDING_METHODS:
            bad("crowding", f"one of {CROWDING_METHODS}")
        if not _is_int(self.rtr_window) or self.rtr_window < 1:
            bad("rtr_window", "an int >= 1")
        if self.crowding == "rtr" and self.rtr_window > self.pop_size:
            bad("rtr_window", f"an int in [1, pop_size={self.pop_size}] when crowding='rtr'")

    @property
    def num_pairs(self) -> int:
        return self.pop_size // 2

    @property
    def fresh_copies(self) -> int:
        """Extra copies of the best going in that ``generation`` evaluates beside the population,
        so that its fresh score is a mean over >= FRESH_ROLLOUTS rollouts: 0 at 4 rollouts (the
        paper's), 3 at 1 rollout."""
        return -(-FRESH_ROLLOUTS // self.rollouts) - 1

    @property
    def leg_offset(self) -> np.ndarray:
        """Per-gene leg modification offset (8,) in pixels."""
        return (self.leg_offset_frac * (morphology.HIGH - morphology.LOW)).astype(np.float32)


@flax.struct.dataclass
class Population:
    """An agent-population (or any batch of individuals); a leading axis stacks individuals."""

    weights: jax.Array  # (P, 2720) float32
    legs: jax.Array  # (P, 8) float32 pixels
    fitness: jax.Array  # (P,) float32, the last evaluated fitness (-inf: not evaluated)

    @property
    def size(self) -> int:
        return self.fitness.shape[-1]


@flax.struct.dataclass
class GenStats:
    """Per-generation statistics, all of the survivors (the returned population)."""

    best_fitness: jax.Array  # () float32
    mean_fitness: jax.Array  # () float32
    median_fitness: jax.Array  # () float32
    diversity: jax.Array  # () float32, see ``diversity``
    evaluations: jax.Array  # () int32, evaluations spent this generation (= 2 * P)
    best_legs: jax.Array  # (8,) legs of the best survivor
    best_weights: jax.Array  # (2720,) its weights
    # () int32: non-finite episodes + non-finite fitness values among this generation's 2P
    # evaluations (see ``eval_with_nonfinite``); None where an optimiser does not count them
    nonfinite: jax.Array | None = None
    # () float32: the best individual going into the generation (by its stored fitness), freshly
    # re-evaluated in step 1 (as POET scores a population: a new mean over >= 4 rollouts, with
    # ``cfg.fresh_copies`` extra copies where cfg.rollouts < 4); NaN if unknown
    fresh_best: jax.Array | float = float("nan")
    env_steps: jax.Array | int = 0  # () int32: env steps of the generation's episodes (0: unknown)


def _concat(*pops: Population) -> Population:
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *pops)


def _interleave(a: Population, b: Population) -> Population:
    """[a0, b0, a1, b1, ...] along the leading axis."""
    return jax.tree.map(lambda x, y: jnp.stack([x, y], axis=1).reshape((-1,) + x.shape[1:]), a, b)


def _take(pop: Population, idx: jax.Array) -> Population:
    return jax.tree.map(lambda x: x[idx], pop)


# --------------------------------------------------------------------------------------------------
# Initialisation and evaluation (the operators are in poetjax.variation)
# --------------------------------------------------------------------------------------------------


def init(key: jax.Array, cfg: GAConfig) -> Population:
    """A fresh population: weights U(-b, b) (b = ``cfg.init_bound``), legs uniform in bounds,
    fitness -inf (not evaluated)."""
    k_w, k_l = jax.random.split(key)
    return Population(
        weights=policy.init(k_w, cfg.pop_size, cfg.init_bound),
        legs=morphology.sample(k_l, cfg.pop_size),
        fitness=jnp.full((cfg.pop_size,), -jnp.inf, jnp.float32),
    )


def evaluate(key: jax.Array, pop: Population, env_params: Any, eval_fn: EvalFn) -> Population:
    """``pop`` with its fitness replaced by one fresh ``eval_fn`` call (P evaluations)."""
    return pop.replace(fitness=clean_fitness(eval_fn(key, pop.weights, pop.legs, env_params)))


class Evaluation(NamedTuple):
    """Every optimiser's evaluation result: raw fitness (P,) float32 (NaN / inf kept), nonfinite
    () int32, the non-finite episodes and fitness values among them, and env_steps () int32, the
    env steps its episodes took (0 where the eval_fn does not report them)."""

    fitness: jax.Array
    nonfinite: jax.Array
    env_steps: jax.Array = 0


def eval_with_nonfinite(key: jax.Array, weights: jax.Array, legs: jax.Array, env_params: Any,
                        eval_fn: EvalFn) -> Evaluation:
    """One ``eval_fn`` call: ``Evaluation(raw fitness (P,) float32, nonfinite () int32)``.

    ``nonfinite`` = the episodes whose physics went non-finite (``eval_fn.with_counts`` or
    ``eval_fn.with_nonfinite``, if the eval_fn has one; 0 otherwise) plus the fitness values that
    are not finite (NaN / inf); ``env_steps`` from ``with_counts`` (0 without it).
    """
    counts, fn = getattr(eval_fn, "with_counts", None), getattr(eval_fn, "with_nonfinite", None)
    steps = jnp.int32(0)
    if counts is not None:  # (fitness, nonfinite (P,), env steps (P,))
        fitness, per, per_steps = counts(key, weights, legs, env_params)
        episodes = jnp.sum(jnp.asarray(per, jnp.int32), dtype=jnp.int32)
        steps = jnp.sum(jnp.asarray(per_steps, jnp.int32), dtype=jnp.int32)
    elif fn is None:
        fitness, episodes = eval_fn(key, weights, legs, env_params), jnp.int32(0)
    else:
        fitness, per = fn(key, weights, legs, env_params)
        episodes = jnp.sum(jnp.asarray(per, jnp.int32), dtype=jnp.int32)
    fitness = jnp.asarray(fitness, jnp.float32)
    return Evaluation(fitness, episodes + jnp.sum(~jnp.isfinite(fitness), dtype=jnp.int32), steps)


def nonfinite_of(stats: GenStats) -> jax.Array:
    """``stats.nonfinite`` as an int32 array (0 where the optimiser did not count)."""
    return jnp.int32(0) if stats.nonfinite is None else jnp.asarray(stats.nonfinite, jnp.int32)


def _evaluate_counted(key, pop: Population, env_params, eval_fn) -> tuple[Population, Evaluation]:
    ev = eval_with_nonfinite(key, pop.weights, pop.legs, env_params, eval_fn)
    return pop.replace(fitness=clean_fitness(ev.fitness)), ev


def _l1(a: jax.Array, b: jax.Array) -> jax.Array:
    return ordered_sum(jnp.abs(a - b), -1)


def _compete(pop: Population, targets: jax.Array, children: Population) -> Population:
    """Children (m,) compete for population slots ``targets`` (m,); returns the new population.

    Equivalent to processing the children one after another in index order, each replacing the
    CURRENT occupant of its slot if strictly fitter: a slot ends up with the first individual of
    (occupant, its challengers in order) that has the highest fitness. So the population size never
    changes, no slot's fitness ever decreases, and a tie keeps the occupant.
    """
    m = targets.shape[0]
    occupant = clean_fitness(pop.fitness)
    cf = clean_fitness(children.fitness)
    best = jnp.full_like(occupant, -jnp.inf).at[targets].max(cf)
    order = jnp.arange(m, dtype=jnp.int32)
    first = jnp.full(occupant.shape, m, jnp.int32).at[targets].min(
        jnp.where(cf == best[targets], order, m))
    win = (best > occupant) & (first < m)
    src = jnp.where(win, first, 0)
    return jax.tree.map(
        lambda old, new: jnp.where(win.reshape((-1,) + (1,) * (old.ndim - 1)), new[src], old),
        pop.replace(fitness=occupant), children)


def crowd(parents_a: Population, parents_b: Population, children1: Population,
          children2: Population, cfg: GAConfig, key: jax.Array | None = None, *,
          pop: Population | None = None, idx_a: jax.Array | None = None,
          idx_b: jax.Array | None = None) -> Population:
    """Survivor selection; returns the next population (same size as the current one).

    The current population is ``pop`` with parent slots ``idx_a``/``idx_b`` (n,) (what
    ``generation`` passes). Without them it is ``concat(parents_a, parents_b)`` with pair k's parents
    in slots k and n + k (the classic setting where the pairs partition the population).
    Children must carry their evaluated fitness.

    ``cfg.crowding == "deterministic"`` (Mengshoel & Goldberg 2008), distance d = L1 between legs:
    if d(a, c1) + d(b, c2) <= d(a, c2) + d(b, c1) then c1 competes with a and c2 with b, otherwise
    c1 with b and c2 with a; the child replaces the parent's slot only if STRICTLY fitter.

    ``cfg.crowding == "rtr"`` (restricted tournament replacement; needs ``key``): each child draws
    ``rtr_window`` distinct random members of the current population and competes with the most
    similar one (L1 legs; first on ties), replacing it only if strictly fitter. All windows are drawn
    and all nearest members found in the population as it was before survivor selection.

    Several children may compete for one slot (with tournament selection a parent can be in several
    pairs, or twice in one pair; in RTR windows overlap). This is resolved as if the children were
    processed sequentially in pair order (pair k's child 1, then its child 2), each against the slot's
    CURRENT occupant: the slot keeps the fittest of its occupant and all its challengers (the
    occupant on a tie, else the earliest challenger). The result does not depend on any scatter
    order, every slot's fitness is non-decreasing, and the population size stays fixed.
    """
    n = parents_a.fitness.shape[0]
    if pop is None:
        pop = _concat(parents_a, parents_b)
        idx_a = jnp.arange(n, dtype=jnp.int32)
        idx_b = jnp.arange(n, 2 * n, dtype=jnp.int32)
    children = _interleave(children1, children2)  # pair k's child 1 at 2k, child 2 at 2k + 1

    if cfg.crowding == "deterministic":
        if idx_a is None or idx_b is None:
            raise ValueError("crowd: idx_a and idx_b are required together with pop")
        # Distances to the parents' genes (the ones used by crossover).
        a, b = parents_a.legs, parents_b.legs
        c1, c2 = children1.legs, children2.legs
        straight = _l1(a, c1) + _l1(b, c2) <= _l1(a, c2) + _l1(b, c1)
        t1 = jnp.where(straight, idx_a, idx_b)
        t2 = jnp.where(straight, idx_b, idx_a)
        targets = jnp.stack([t1, t2], axis=1).reshape(-1)
    elif cfg.crowding == "rtr":
        if key is None:
            raise ValueError("crowd: crowding='rtr' needs a key")
        window = sample_distinct(key, pop.fitness.shape[0], children.fitness.shape[0], cfg.rtr_window)
        dist = _l1(pop.legs[window], children.legs[:, None, :])  # (m, window)
        targets = jnp.take_along_axis(window, jnp.argmin(dist, axis=1)[:, None], axis=1)[:, 0]
    else:  # pragma: no cover - GAConfig validates
        raise ValueError(f"unknown crowding {cfg.crowding!r}")
    return _compete(pop, targets.astype(jnp.int32), children)


def diversity(legs: jax.Array) -> jax.Array:
    """Morphological diversity () float32 of legs (P, 8) (paper §4.1).

    An individual's diversity is its mean L1 distance to the P - 1 others; the population's is the
    mean over individuals (0 for P < 2).
    """
    legs = jnp.asarray(legs, jnp.float32)
    p = legs.shape[0]
    if p < 2:
        return jnp.float32(0.0)
    d = jnp.abs(legs[:, None, :] - legs[None, :, :])  # (P, P, 8)
    return (ordered_sum(d, axis=None) / (p * (p - 1))).astype(jnp.float32)


def stats(pop: Population, evaluations, nonfinite=0, fresh_best=jnp.nan, env_steps=0) -> GenStats:
    """Statistics of a population (best, mean, median fitness, diversity, best individual) and the
    generation's ``nonfinite`` count, ``fresh_best`` and ``env_steps`` (see GenStats)."""
    f = clean_fitness(pop.fitness)
    i = jnp.argmax(f)
    return GenStats(best_fitness=f[i], mean_fitness=ordered_mean(f), median_fitness=jnp.median(f),
                    diversity=diversity(pop.legs), evaluations=jnp.asarray(evaluations, jnp.int32),
                    best_legs=pop.legs[i], best_weights=pop.weights[i],
                    nonfinite=jnp.asarray(nonfinite, jnp.int32),
                    fresh_best=jnp.asarray(fresh_best, jnp.float32),
                    env_steps=jnp.asarray(env_steps, jnp.int32))


def generation(key: jax.Array, pop: Population, env_params: Any, cfg: GAConfig,
               eval_fn: EvalFn) -> tuple[Population, GenStats]:
    """One GA generation; returns (next population, its GenStats). Spends 2 * P evaluations.

    1. Re-evaluate ``pop`` in ``env_params`` (the stored fitness is replaced: fitness is noisy);
       with fewer than FRESH_ROLLOUTS rollouts, ``cfg.fresh_copies`` copies of the best going in
       are evaluated in the same call, for ``fresh_best`` only (the children's pass evaluates as
       many copies of the child in that slot, unused, so both passes have one shape).
    2. P tournaments of ``tournament_size`` (``tournament``), winners shuffled into P/2 pairs.
    3. Uniform crossover, then mutation of both children.
    4. Evaluate all P children with one ``eval_fn`` call.
    5. Survivor selection (``crowd``) into the population's own slots: for deterministic crowding
       each child competes against its parent's CURRENT slot, replacement applied per pair in pair
       order (see ``crowd``), so duplicate parents are well-defined and the size stays P.

    Jit with ``jax.jit(generation, static_argnames=("cfg", "eval_fn"))`` or use ``make_generation``;
    vmappable over a leading pair axis of ``(key, pop, env_params)``.
    """
    p = pop.fitness.shape[0]
    if p != cfg.pop_size:
        raise ValueError(f"population has {p} individuals but cfg.pop_size = {cfg.pop_size}")
    k_eval, k_tour, k_shuf, k_cross, k_mut, k_child, k_crowd = jax.random.split(key, 7)
    breed_keys = (k_tour, k_shuf, k_cross, k_mut)

    best_in = jnp.argmax(clean_fitness(pop.fitness))  # the best going in (by its stored fitness)
    copies = cfg.fresh_copies

    def evaluate_then_breed(target, k):
        """Evaluate ``target`` (and ``copies`` of its slot ``best_in``); its children are the next
        target (used after the first pass)."""
        if copies:
            target = _concat(target, _take(target, jnp.full((copies,), best_in)))
        evaluated, ev = _evaluate_counted(k, target, env_params, eval_fn)
        counts = (jnp.asarray(ev.nonfinite, jnp.int32), jnp.asarray(ev.env_steps, jnp.int32))
        evaluated, extra = _take(evaluated, slice(0, p)), evaluated.fitness[p:]
        return _breed(breed_keys, evaluated, cfg), (evaluated, counts, extra)

    # steps 1 and 4 as one loop of two passes (the population, then its children): the program
    # holds the episode loop once, not twice (compile 25-30 % shorter, docs/design.md); each
    # pass computes what the two calls did (tests/test_ga.py checks it against them)
    _, (both, (nonfinite, env_steps), extra) = jax.lax.scan(evaluate_then_breed, pop,
                                                             jnp.stack([k_eval, k_child]))
    pop, children = _take(both, 0), _take(both, 1)
    fresh = pop.fitness[best_in]
    if copies:  # every copy's fitness is a mean over cfg.rollouts episodes, as the best's own
        fresh = ordered_mean(jnp.concatenate([fresh[None], extra[0]]))
    idx_a, idx_b = _parents(k_tour, k_shuf, pop, cfg)  # the pairs the children were bred from
    parents_a, parents_b = _take(pop, idx_a), _take(pop, idx_b)
    c1, c2 = _take(children, slice(0, None, 2)), _take(children, slice(1, None, 2))

    new_pop = crowd(parents_a, parents_b, c1, c2, cfg, k_crowd, pop=pop, idx_a=idx_a, idx_b=idx_b)
    return new_pop, stats(new_pop, 2 * p, nonfinite.sum(), fresh_best=fresh,
                          env_steps=env_steps.sum())


def _parents(k_tour, k_shuf, pop: Population, cfg: GAConfig):
    """Step 2 of ``generation``: the parent indices idx_a, idx_b (P/2,) of the P/2 pairs."""
    p = pop.fitness.shape[0]
    winners = jax.random.permutation(k_shuf, variation.tournament(k_tour, pop.fitness, p, cfg.tournament_size))
    return winners[: p // 2], winners[p // 2:]


def _breed(keys, pop: Population, cfg: GAConfig) -> Population:
    """Steps 2-3 of ``generation`` on an evaluated population, keys (tournament, shuffle,
    crossover, mutation): the P mutated children, in pair order (child 1 and 2 of pair 0, ...)."""
    k_tour, k_shuf, k_cross, k_mut = keys
    idx_a, idx_b = _parents(k_tour, k_shuf, pop, cfg)
    c1, c2 = variation.crossover(k_cross, _take(pop, idx_a), _take(pop, idx_b))
    children = _interleave(c1, c2)
    w, l = variation.mutate(k_mut, children.weights, children.legs, cfg)
    return Population(weights=w, legs=l, fitness=children.fitness)


def make_generation(cfg: GAConfig, eval_fn: EvalFn) -> Callable[[jax.Array, Population, Any],
                                                                 tuple[Population, GenStats]]:
    """A jitted ``(key, pop, env_params) -> (pop, stats)`` for this config and eval_fn."""
    return jax.jit(functools.partial(generation, cfg=cfg, eval_fn=eval_fn))
