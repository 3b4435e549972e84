"""One process of the 2-process loopback test (tests/test_scale.py): argv = process_id port."""

import json
import sys

pid, port = int(sys.argv[1]), int(sys.argv[2])
from poetjax import distributed  # noqa: E402

distributed.initialize(f"127.0.0.1:{port}", 2, pid)

import jax  # noqa: E402
import numpy as np  # noqa: E402

from poetjax.stand_in import fake_eval_fn  # noqa: E402
from poetjax import ga, terrain  # noqa: E402

cfg = ga.GAConfig(pop_size=8)
gen = ga.make_generation(cfg, fake_eval_fn)
key = jax.random.PRNGKey(0)
pop = distributed.global_population(ga.init(key, cfg))
env = terrain.make(roughness=1.0)
for i in range(3):
    pop, stats = gen(jax.random.fold_in(key, i), pop, env)
full = distributed.gather(pop)
if distributed.is_main():
    print(json.dumps({"processes": jax.process_count(), "devices": len(jax.devices()),
                      "fitness": np.asarray(full.fitness).tolist(),
                      "legs_sum": float(np.asarray(full.legs, np.float64).sum())}))
