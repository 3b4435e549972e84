"""`python -m experiments.render RUN_DIR --out FILE.{gif,mp4}`: watch a run's evolved walkers.

Usage::

    python -m experiments.render runs/poet-smoke --out best.gif            # every population
    python -m experiments.render runs/poet-smoke --pair 2 --best 3 --out pair2.gif

Rolls out, on the real physics, the best walker (``--best K``: the K best) of each population of a
finished run (``final_population.npz``) in its own environment (Static: the flat one; RRI: each
of its five; POET: each active pair's; ``--pair N``: only the N-th) and writes the episodes one
after another into one GIF, or an MP4 when ffmpeg is available (else the GIF, with a note). Each
episode is at least ``poetjax.clips.MIN_FRAMES`` frames: one that ends early holds its last frame.
``--steps`` (default: the run's horizon), ``--every`` (states per frame; default 2, more for long
horizons), ``--seed`` (the terrain and push of the episodes). The horizon is the run's own.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from poetjax import quiet


def _positive(name):
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = {text!r} is invalid: must be an int")
        if v < 1:
            raise argparse.ArgumentTypeError(f"{name} = {v} is invalid: must be an int >= 1")
        return v
    return parse


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m experiments.render",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("run", help="a finished run directory")
    ap.add_argument("--out", required=True, help="the clip: FILE.gif or FILE.mp4")
    ap.add_argument("--pair", type=int, default=None, metavar="N",
                    help="only the N-th population/environment (POET: active pair N, RRI: its "
                         "environment N)")
    ap.add_argument("--best", type=_positive("--best"), default=1, metavar="K",
                    help="the K best walkers of each population (default 1)")
    ap.add_argument("--steps", type=_positive("--steps"), default=None,
                    help="env steps per episode (default: the run's horizon, max_steps)")
    ap.add_argument("--every", type=_positive("--every"), default=None,
                    help="draw every N-th state (default 2; more for long horizons)")
    ap.add_argument("--seed", type=int, default=0, help="PRNG seed of the episodes (default 0)")
    args = ap.parse_args(argv)
    quiet.third_party_warnings()
    if args.seed < 0:
        raise SystemExit(f"--seed = {args.seed} is invalid: must be an int >= 0")
    if Path(args.out).suffix.lower() not in (".gif", ".mp4"):
        raise SystemExit(f"--out = {args.out!r} is invalid: must end in .gif or .mp4")
    from poetjax import clips, compile_cache
    from poetjax.analysis import rundirs

    try:
        run = rundirs.load(args.run)
    except FileNotFoundError as e:
        raise SystemExit(f"cannot render {args.run}: {e}") from None
    steps = args.steps or run.max_steps
    if steps > run.max_steps:
        raise SystemExit(f"--steps = {steps} is invalid: must be an int in [1, {run.max_steps}] "
                         f"(the run's horizon)")
    compile_cache.enable()
    print(f"[render] {run.label}: rolling out on the real physics (the first episode traces and "
          f"compiles the physics step: 20-40 s on a CPU, less from the compilation cache "
          f"{compile_cache.directory()})", flush=True)
    t0 = time.perf_counter()
    try:
        res = clips.best_walkers_clip(run.final, run.method, args.out, run.max_steps,
                                      pair=args.pair, k=args.best, steps=steps,
                                      every=args.every, seed=args.seed, title=run.label)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    if res["note"]:
        print(f"[render] {res['note']}", flush=True)
    for s in res["segments"]:
        print(f"[render] {s['label']}, #{s['rank']} (individual {s['index']}): stored fitness "
              f"{s['fitness']:.2f}, this episode's return {s['return']:.2f}", flush=True)
    print(f"[render] {res['frames']} frames -> {res['path']} ({time.perf_counter() - t0:.0f} s)",
          flush=True)
    return res


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1:])
