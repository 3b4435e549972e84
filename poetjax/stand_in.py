"""The stand-in evaluation: a cheap, deterministic, trainable fitness in place of the physics.

``--evaluation stand-in`` (config.json ``run.evaluation``) runs a whole method with it, so run,
resume and kill tests, the notebooks' quick looks and the report's plumbing take seconds on a CPU.
It is recorded in config.json, so a stand-in run can never be resumed as a physics one, and the
report scores a stand-in run's populations with it again (``EVALUATIONS``, ``eval_fn_for``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from poetjax import morphology, terrain

EVALUATIONS = ("physics", "stand-in")  # config.json run.evaluation


def fake_eval_fn(key, weights, legs, env_params):
    """Stand-in fitness (P,) float32 of weights (P, W >= 16), legs (P, 8) in one environment.

    ``200 tanh(mean of the first 16 weights) + 150 exp(-10 * mean squared relative leg error to an
    environment-dependent target) - difficulty(env) + N(0, 3^2)``, so the GA can improve it, harder
    environments score lower (the minimal criteria are meaningful), and it is pure and vmappable.
    """
    f = terrain.feature_vector(env_params)
    difficulty = 10.0 * f[0] + 20.0 * f[2] + 30.0 * f[4] + 30.0 * f[6] + 5.0 * f[7]
    low, high = jnp.asarray(morphology.LOW), jnp.asarray(morphology.HIGH)
    target = low + (high - low) * (0.5 + 0.3 * jnp.tanh(difficulty / 50.0))
    err = jnp.mean(((legs - target) / (high - low)) ** 2, axis=-1)
    skill = 200.0 * jnp.tanh(jnp.mean(weights[:, :16], axis=-1))
    noise = 3.0 * jax.random.normal(key, (weights.shape[0],))
    return (skill + 150.0 * jnp.exp(-10.0 * err) - difficulty + noise).astype(jnp.float32)


eval_fn = fake_eval_fn  # the stand-in by its plain name (the stored programs key on __name__)


def evaluation_of(run: dict) -> str:
    """config.json ``run``'s evaluation: ``run.evaluation``; a run directory written before the
    field existed recorded ``run.fake_eval`` (true: the stand-in), or nothing (the physics)."""
    if "evaluation" in run:
        return run["evaluation"]
    return EVALUATIONS[1] if run.get("fake_eval") else EVALUATIONS[0]


def eval_fn_for(evaluation: str, rollouts: int, max_steps: int, devices: int):
    """The EvalFn of ``evaluation``: the stand-in, or ``poetjax.evaluate.make_eval_fn`` (imported
    here, lazily: a stand-in run never loads the physics)."""
    if evaluation not in EVALUATIONS:
        raise ValueError(f"evaluation = {evaluation!r} is invalid: must be one of {EVALUATIONS}")
    if evaluation == "stand-in":
        return fake_eval_fn
    from poetjax.evaluate import make_eval_fn

    return make_eval_fn(rollouts=rollouts, max_steps=max_steps, devices=devices)
