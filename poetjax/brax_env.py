"""A brax ``Env`` for one fixed body and terrain, so brax's own trainers (e.g. PPO) can train a walker.

``WalkerEnv(legs, env_params)`` wraps ``poetjax.env``: ``reset(rng)`` builds a fresh terrain from the
environment parameters (as every poetjax rollout does), ``step(state, action)`` advances 20 ms.
Episodes end on a fall, at the flag, or at ``max_steps``; brax's EpisodeWrapper may cut them earlier.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from poetjax import env as walker_env
from poetjax import morphology, terrain


class WalkerEnv(Env):
    """The bipedal walker with legs (8,) px and one ``terrain.EnvParams`` as a brax Env."""

    def __init__(self, legs=None, env_params: terrain.EnvParams | None = None,
                 max_steps: int = walker_env.MAX_STEPS):
        legs = morphology.DEFAULT_LEGS if legs is None else legs
        self._legs = jnp.asarray(morphology.validate(legs))
        params = terrain.flat() if env_params is None else env_params
        terrain.validate(params)
        self._params = params
        self._max_steps = int(max_steps)

    def reset(self, rng: jax.Array) -> State:
        ws = walker_env.reset(rng, self._legs, self._params)
        zero = jnp.zeros(())
        return State(pipeline_state=ws, obs=ws.obs, reward=zero, done=zero,
                     metrics={"x": ws.hull_pos[0], "fell": zero}, info={})

    def step(self, state: State, action: jax.Array) -> State:
        ws = walker_env.step(state.pipeline_state, action, self._max_steps)
        metrics = {**state.metrics, "x": ws.hull_pos[0], "fell": ws.fell.astype(jnp.float32)}
        return state.replace(pipeline_state=ws, obs=ws.obs,
                             reward=jnp.where(state.pipeline_state.done, 0.0, ws.reward),
                             done=ws.done.astype(jnp.float32), metrics=metrics)

    @property
    def observation_size(self) -> int:
        return 24

    @property
    def action_size(self) -> int:
        return 4

    @property
    def backend(self) -> str:
        return "generalized"


def _device_put_replicated(x, devices):
    """jax < 0.10's ``device_put_replicated`` (removed in 0.10; brax 0.14.2's PPO still calls it):
    stack ``len(devices)`` copies along a new leading axis sharded over ``devices``."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(list(devices), ("d",))
    sharding = NamedSharding(mesh, PartitionSpec("d"))
    return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)),
                                                 sharding), x)


def train_ppo(environment: Env, **kwargs):
    """brax's PPO (``brax.training.agents.ppo.train.train``) on a WalkerEnv, with the one jax
    compatibility shim it needs under jax >= 0.10. Returns (make_policy, params, metrics)."""
    from brax.training.agents.ppo import train as ppo

    if "device_put_replicated" not in jax.__dict__:
        jax.device_put_replicated = _device_put_replicated
    return ppo.train(environment=environment, **kwargs)
