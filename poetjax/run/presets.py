"""One table of run settings: method x preset -> config, run length, horizon, checkpoint period.

Presets (``build_config``). Every method of a preset runs the same number of generations
(``GENERATIONS``), so a study compares populations of equal age; no preset caps the total
evaluations (a ``budget`` adds such a cap; a run stops at whichever limit comes first, and
config.json's ``run.limit`` says which govern: ``"generations"`` or ``"generations or budget"``).

* ``paper``: the paper's values (P = 192, 4 rollouts, 1000-step episodes, 1000 generations: a
  Static run's 384 000 evaluations, and POET's root pair trains as long with up to 20 pairs).
* ``cpu``: the paper's GA, episodes and criteria (P = 192, horizon 1000, 4 rollouts, POET's
  200 / 50-300, RRI's 150) with the original code's survivor selection, restricted tournament
  replacement (window 20), instead of the paper's deterministic crowding, at most 4 POET pairs
  (20 children, creation every 20, transfer every 5 generations) and 200 generations. RTR because
  on Static seed 0 it was the only selection whose fresh best passed 100 (median 95.1 over
  generations 148-200, crowding ≈ 36-44 over its 200 and ≈ 60 by 413; docs/design.md). P = 192
  rather than fewer: on a 2-core CPU a generation's fixed cost per step makes P 64 cost 140 ms
  per evaluation against P 192's 90, and P 64 stood still longer.
* ``quick``: for a CPU: P = 32, 400-step episodes, fewer POET pairs/children, thresholds scaled by
  the horizon (400/1000), 50 generations (a quick POET run is about an hour on a 2-core CPU;
  docs/benchmark.md "Run time" says how that was estimated).
* ``smoke``: tiny (P = 8, 100-step episodes, <= 4 pairs, creation every 4 generations, thresholds
  lowered so that environments get created and RRI hardens), 16 generations: a whole run in under
  ~3 minutes on 2 CPU cores including compilation.

Methods are independent: a run's key is ``method_key(method, seed)`` = ``fold_in(PRNGKey(seed),
method.key_id)``, so no two methods of one seed share random draws (initial population included;
docs/design.md "Independent methods"). ``method`` is a ``poetjax.methods`` entry or its name.
"""

from __future__ import annotations

import dataclasses

import jax

from poetjax import es, ga, methods, optimizers, runfiles

PRESETS = ("paper", "cpu", "quick", "smoke")
GENERATIONS = {"paper": 1000, "cpu": 200, "quick": 50, "smoke": 16}  # every method's run length
LIMITS = ("generations", "generations or budget")  # config.json run.limit
HORIZON = {"paper": 1000, "cpu": 1000, "quick": 400, "smoke": 100}
CHECKPOINT_EVERY = {"paper": 10, "cpu": 5, "quick": 5, "smoke": 2}
ES_PAIRS = {"paper": 256, "cpu": 64, "quick": 32, "smoke": 8}  # K: 2K + 1 evaluations per ES generation
KEEP = 3  # checkpoints kept by default
# The longest episode horizon accepted (--max-steps): 10x the paper's 1000 steps, 200 s of simulated
# time at 50 FPS, in which even a walker at 0.45 m/s reaches the flag (88.7 m); beyond it an episode
# only adds standing still, while every evaluation of the run costs max_steps physics steps.
MAX_STEPS_MAX = 10_000
SEED_MAX = 2**63 - 1


def method_key(method, seed: int) -> jax.Array:
    """The root key of a run of ``method``: ``fold_in(PRNGKey(seed), method.key_id)``, so two
    methods of one seed draw independent streams (partitionable threefry would otherwise make
    ``split(k, 2)[:2] == split(k, 4)[:2]``, pairing Static's and RRI's draws)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), methods.entry(method).key_id)


def run_limit(budget) -> str:
    """config.json ``run.limit``: which limits end a run (the preset's generations always do)."""
    return LIMITS[0] if budget is None else LIMITS[1]


def build_config(method, preset: str, budget: int | None = None,
                 optimizer: str | None = None):
    """The method's config dataclass for a preset; ``budget``: an optional evaluation cap (no
    preset has one: runs are as long as ``GENERATIONS[preset]``).

    ``optimizer="es"``: the same config with ``optimizer="es"`` and ``es.antithetic_pairs =
    ES_PAIRS[preset]`` (paper: 256, i.e. Wang et al.'s 512 perturbations; quick / smoke: 2K + 1 close
    to the GA's 2P evaluations per generation), other ES values at their POET defaults.
    """
    if optimizer not in (None, "ga"):
        if optimizer not in optimizers.NAMES:
            raise ValueError(f"--optimizer = {optimizer!r} is invalid: must be one of "
                             f"{optimizers.NAMES}")
        cfg = build_config(method, preset, budget)
        return dataclasses.replace(cfg, optimizer=optimizer,
                                   es=es.ESConfig(antithetic_pairs=ES_PAIRS[preset]))
    m = methods.entry(method)
    if preset not in PRESETS:
        raise ValueError(f"--preset = {preset!r} is invalid: must be one of {PRESETS}")
    scale = HORIZON[preset] / 1000.0
    gcfg = {"paper": ga.GAConfig(), "cpu": ga.GAConfig(crowding="rtr"),
            "quick": ga.GAConfig(pop_size=32),
            "smoke": ga.GAConfig(pop_size=8)}[preset]
    extra = {} if budget is None else {"budget": int(budget)}
    if m.name == "poet":
        kw = {"paper": {},
              "cpu": dict(max_pairs=4, create_every=20, archive_capacity=128),
              "quick": dict(max_pairs=8, num_children=8, create_every=20,
                            repro_threshold=200.0 * scale, mc_low=50.0 * scale,
                            mc_high=300.0 * scale, archive_capacity=256),
              "smoke": dict(max_pairs=4, transfer_every=2, create_every=4, num_children=4,
                            repro_threshold=-90.0, mc_low=-200.0, mc_high=400.0,
                            archive_capacity=64)}[preset]
    elif m.name == "rri":
        kw = {"paper": {}, "cpu": {}, "quick": {"harden_threshold": 150.0 * scale},
              "smoke": {"harden_threshold": -50.0}}[preset]
    else:
        kw = {}
    return m.Config(ga=gcfg, **kw, **extra)


def config_from_saved(method, saved: dict):
    """The method's config dataclass from a config.json dict (``poetjax.runfiles``)."""
    return runfiles.config_from_dict(methods.entry(method).Config, saved["config"])
