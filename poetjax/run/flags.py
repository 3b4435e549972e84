"""The run options of ``python -m experiments.{poet,rri,static}``: their one definition (names,
types, defaults, help), shared by the programs, the library's ``main`` and the tests.

``--seed`` ``--budget`` (an optional cap on the total evaluations) ``--generations`` (stop after this
many in total; default ``presets.GENERATIONS``; may be raised on ``--resume``) ``--out RUN_DIR``
``--resume RUN_DIR`` ``--preset`` ``--checkpoint-every`` ``--keep`` ``--max-steps`` ``--optimizer``
``--evaluation {physics,stand-in}`` (``poetjax.stand_in``; ``--fake-eval`` is its older spelling)
``--set FIELD=VALUE`` / ``--config FILE.json`` (``overrides``) ``--render-every G`` (clips,
``poetjax.clips``) ``--step-delay S`` (pause S seconds after every generation and announce every
checkpoint save before it starts: to watch a run, or to interrupt it at a known point, as the
kill tests do); scale-out: ``--seeds``, ``--seed-batching``, ``--devices``, ``--shard``,
``--coordinator/--num-processes/--process-id`` or ``--distributed`` (docs/scaling.md).
"""

from __future__ import annotations

import argparse

from poetjax import optimizers, seeds, stand_in
from poetjax.run.presets import GENERATIONS, PRESETS

G = GENERATIONS


def parser(method: str) -> argparse.ArgumentParser:
    """The argparse parser of ``python -m experiments.<method>``."""
    p = argparse.ArgumentParser(prog=f"python -m experiments.{method}",
                                description=f"Run {method.upper()} (poetjax).")
    a = p.add_argument
    a("--seed", type=int, default=None, help="PRNG seed (default 0)")
    a("--budget", type=int, default=None, help="optional cap on the total evaluations (default: "
      "none; the run stops at whichever of --generations / --budget comes first)")
    a("--generations", type=int, default=None, help="stop after this many generations in total "
      f"(default: the preset's, paper {G['paper']}, cpu {G['cpu']}, quick {G['quick']}, smoke "
      f"{G['smoke']}; may be "
      "raised on --resume)")
    a("--out", type=str, default=None, help="run directory (default runs/<name>)")
    a("--resume", type=str, default=None, metavar="RUN_DIR",
      help="continue the run in RUN_DIR from its latest checkpoint")
    a("--preset", choices=PRESETS, default=None, help="default paper")
    a("--checkpoint-every", type=int, default=None,
      help="checkpoint every N generations (default: paper 10, cpu 5, quick 5, smoke 2)")
    a("--keep", type=int, default=None, help="checkpoints kept (default 3)")
    a("--max-steps", type=int, default=None,
      help="episode horizon in steps (default: paper and cpu 1000, quick 400, smoke 100)")
    a("--optimizer", choices=optimizers.NAMES, default=None,
      help="agent optimiser: ga (the paper's GA on body + controller, default) or es (OpenAI-ES "
           "on the controller, fixed default body, as Wang et al.'s POET)")
    a("--evaluation", choices=stand_in.EVALUATIONS, default=None,
      help="physics (default) or stand-in: a cheap deterministic fitness instead of the walker "
           "(poetjax.stand_in; for tests and quick looks; recorded in config.json)")
    a("--fake-eval", action="store_const", const=True, default=None,
      help="the same as --evaluation stand-in")
    a("--seeds", type=str, default=None, metavar="LIST",
      help="run several seeds in one program (e.g. 0-9 or 0,3,5): one run directory per seed "
           "under --out, each identical to that seed run alone")
    a("--seed-batching", choices=seeds.MODES, default="map",
      help="how --seeds share the program: map (default; each seed bit-identical to it run alone) "
           "or vmap (vectorised over seeds: faster on accelerators, equal to a lone run only to "
           "float32 round-off with the real physics)")
    a("--devices", type=int, default=None, metavar="N",
      help="devices every evaluation's walkers are split over (default: on a CPU one host device "
           "per core, elsewhere every device; a resume uses the run's recorded count)")
    for flag, text in (
            ("--allow-device-change", "resume on another --devices count than the run was made "
             "with (the continued run then differs from an uninterrupted one by float32 "
             "round-off)"),
            ("--shard", "split every population's individuals over all devices (the same search; "
             "with the real physics equal to one device up to float32 round-off); always on with "
             "several processes"),
            ("--distributed", "join a jax.distributed run autodetected from SLURM / Open MPI")):
        a(flag, action="store_true", help=text)
    a("--coordinator", type=str, default=None, metavar="HOST:PORT",
      help="jax.distributed coordinator (process 0's address); with --num-processes and "
           "--process-id")
    a("--num-processes", type=int, default=None, help="processes in the run")
    a("--process-id", type=int, default=None, help="this process's index")
    a("--set", action="append", default=None, metavar="FIELD=VALUE",
      help="set any config field by its config.json name (e.g. ga.pop_size=64, mc_high=250, "
           "es.sigma=0.05) or run option (max_steps=80, generations=5); repeatable; checked by "
           "the config's validators")
    a("--config", dest="config_file", default=None, metavar="FILE.json",
      help="settings from a JSON file (a run's config.json, or {field: value}), applied on top "
           "of the preset and below the flags and --set")
    a("--render-every", type=int, default=None, metavar="G",
      help="every G generations write a clip of the best walker of each population to "
           "RUN_DIR/clips/ (default: off; needs the real physics)")
    a("--step-delay", type=float, default=0.0, metavar="S",
      help="pause S seconds after every generation and announce each checkpoint save before it "
           "starts (to watch a run, or to interrupt it at a known point; default 0)")
    return p

