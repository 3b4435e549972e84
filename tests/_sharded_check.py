"""Run under XLA_FLAGS=--xla_force_host_platform_device_count=4 by tests/test_scale.py."""

import json
import sys

import jax
import numpy as np

from poetjax.run.presets import build_config
from poetjax.stand_in import fake_eval_fn
from poetjax import curricula, ga, poet, seeds, sharding, terrain


def same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True) for x, y in zip(la, lb))


def close(a, b):
    """Metrics (means over sharded axes) may differ in reduction order: float32 round-off only."""
    return all(np.allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), rtol=1e-5,
                           atol=1e-4, equal_nan=True) for x, y in zip(jax.tree.leaves(a),
                                                                      jax.tree.leaves(b)))


out = {"devices": len(jax.devices())}
mesh = sharding.make_mesh()

# 1. a GA generation, individuals sharded over 4 devices (the fake evaluation keeps this fast; the
# physics is elementwise over individuals, so sharding cannot mix them)
cfg = ga.GAConfig(pop_size=8, rollouts=1)
gen = ga.make_generation(cfg, fake_eval_fn)
key = jax.random.PRNGKey(0)
pop = ga.init(key, cfg)
env = terrain.make(roughness=1.0)
ref = gen(key, pop, env)
sh = gen(key, sharding.shard_population(pop, mesh), env)
out["ga_equal"] = same(ref[0], sh[0]) and close(ref[1], sh[1])  # population bit-identical
out["ga_sharded"] = len(sharding.shard_population(pop, mesh).weights.sharding.device_set)

# 2. POET generations with the fake evaluation, sharded state
pcfg = build_config("poet", "smoke")
st0 = poet.init(jax.random.PRNGKey(1), pcfg)
a, b = st0, sharding.shard_state(st0, mesh, pcfg.ga.pop_size, "poet")
for _ in range(5):
    a, ma = poet.step(a, pcfg, fake_eval_fn)
    b, mb = poet.step(b, pcfg, fake_eval_fn)
out["poet_equal"] = same(a, b) and close(ma, mb)

# 3. two seeds batched in one program == each seed alone (Static and POET)
for name, method in (("static", curricula.Static), ("poet", poet)):
    c = build_config(name, "smoke")
    keys = jax.random.split(jax.random.PRNGKey(2), 2)
    alone = [method.init(k, c) for k in keys]
    batch = {mode: seeds.init(method, keys, c) for mode in seeds.MODES}
    for _ in range(5):
        batch = {mode: seeds.step(method, b, c, fake_eval_fn, mode)[0] for mode, b in batch.items()}
        alone = [method.step(s, c, fake_eval_fn)[0] for s in alone]
    for mode, b in batch.items():
        out[f"seeds_{name}_{mode}_equal"] = all(same(seeds.unstack(b, i), alone[i])
                                                for i in range(2))

# 4. the runner: --shard with batched seeds writes what a plain single-seed run writes
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

from poetjax.run import train  # noqa: E402
from tests.runhelpers import records  # noqa: E402

d = Path(tempfile.mkdtemp())
flags = ["--preset", "smoke", "--evaluation", "stand-in", "--generations", "6"]
train.main("poet", flags + ["--seed", "2", "--out", str(d / "plain")])
train.main("poet", flags + ["--seeds", "1-2", "--shard", "--out", str(d / "sharded")])
a, b = d / "plain", d / "sharded" / "seed2"
fa, fb = np.load(a / "final_population.npz"), np.load(b / "final_population.npz")
out["runner_shard_equal"] = (records(a) == records(b)
                             and all(np.array_equal(fa[k], fb[k]) for k in fa.files)
                             and (a / "morphologies.bin").read_bytes()
                             == (b / "morphologies.bin").read_bytes())
print(json.dumps(out))
sys.stdout.flush()
