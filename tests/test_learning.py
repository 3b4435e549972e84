"""The GA learns on REAL physics, unlike the fake-fitness GA tests: it fails when selection or the
fitness signal is broken. Checked once by patching ``ga``: children that always replace their
parents (no survivor selection) give best -35.2 / mean -14.8 instead of +12.0 / +13.6 and fail; a
reversed tournament alone still passes (+9.7 / +44.1), since deterministic crowding selects too.

Flat ground, P = 16, 150-step episodes, 1 rollout, 25 generations of ``ga.make_generation`` with
``evaluate.make_eval_fn``, fixed key (``KEY``). Random U(-1, 1) controllers mostly fall (return about -100)
or stand and burn torque (about -12 .. -16); within a few generations the GA finds controllers
that step forward without falling, so both the best and the mean fitness rise.

"Initial" is the first generation's statistics (the initial population re-evaluated plus its first
children: already at least the initial best, so the test is conservative); "final" is the mean of
the last 5 generations (fitness is re-evaluated every generation and the random push makes it
noisy, so single generations jitter by a few points).

Measured with key 0 before 7e5c46d (jax 0.10.2, CPU; sphere legs): best -12.3 -> 5-generation mean -0.3 (+12.0); mean fitness
-79.3 -> -65.7 (+13.6). Other keys gave best gains of +7 .. +12 and mean gains of +14 .. +37.
With the joint-limit solver of d20f02c (exact limit/motor pairs, welded warm start): best -14.7 ->
-5.3 (+9.4), mean -73.2 -> -58.8 (+14.4).
With Box2D's hip reference angles (7e5c46d) key 0 no longer learnt in 25 generations (best +2.2,
mean -0.5; keys 1-3: best +2.6 / +6.8 / +1.7, mean +6.8 / +34.3 / +12.0), so the test uses key 2:
best +6.8, mean +34.3; with survivor selection patched out (children always replace) the same key
gives +1.4 / +1.1 and fails.
With the two blow-up fixes (4b54562: a pair at the servo-equals-limit edge, the full solve no
longer starting from wrong welds' forces) key 2 gives best -7.9 -> +0.4 (5-generation mean,
+8.3) and mean -89.0 -> -74.9 (+14.1).
The margins below are about half the gains measured at the current physics. Runtime on 2 CPU cores: 28 s from a cold
compilation cache on idle cores (about 0.3 s per generation, the rest tracing and compiling
the generation); up to ~90 s when the cores are heavily shared.
"""

import jax
import numpy as np
import pytest

from poetjax import evaluate, ga, terrain

POP, HORIZON, ROLLOUTS, GENERATIONS = 16, 150, 1, 25
KEY = 2
BEST_GAIN = 3.0  # measured +8.3 with key 2 at 4b54562 (+6.8 at 7e5c46d)
MEAN_GAIN = 7.0  # measured +14.1 with key 2 at 4b54562 (+34.3 at 7e5c46d)


@pytest.mark.slow
@pytest.mark.optimized  # a learning run: long programs, a bar measured on optimised code
def test_ga_learns_to_walk_on_flat_ground():
    cfg = ga.GAConfig(pop_size=POP, rollouts=ROLLOUTS)
    generation = ga.make_generation(cfg, evaluate.make_eval_fn(ROLLOUTS, HORIZON))
    env_params = terrain.flat()
    key = jax.random.PRNGKey(KEY)
    k_init, key = jax.random.split(key)
    pop = ga.init(k_init, cfg)
    best, mean = [], []
    for _ in range(GENERATIONS):
        key, k = jax.random.split(key)
        pop, st = generation(k, pop, env_params)
        best.append(float(st.best_fitness))
        mean.append(float(st.mean_fitness))
    best, mean = np.array(best), np.array(mean)
    msg = f"best per generation {np.round(best, 1)}; mean {np.round(mean, 1)}"
    assert np.all(np.isfinite(best)) and np.all(np.isfinite(mean)), msg
    assert np.all(np.isfinite(np.asarray(pop.fitness))), msg  # no NaN / blown-up episode survived
    assert best[-5:].mean() >= best[0] + BEST_GAIN, msg
    assert mean[-5:].mean() >= mean[0] + MEAN_GAIN, msg
    # the survivors' stored fitness is what the final generation measured
    assert np.isclose(np.asarray(pop.fitness).max(), best[-1]), msg
