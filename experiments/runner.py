"""Command-line runner shared by ``python -m experiments.{poet,rri,static}``.

Usage::

    python -m experiments.poet --preset quick --seed 1 --out runs/poet-quick-1
    python -m experiments.poet --resume runs/poet-quick-1          # continue after a crash / kill
    python -m experiments.poet --preset smoke --evaluation stand-in --out runs/look  # seconds

The flags are ``poetjax.run.flags`` (``--help``); what a run does is the run library,
``poetjax.run`` (presets, checks, resume planning, run files, the generation loop). This program
parses the flags, checks them, runs and prints the progress lines (``poetjax.run.session.main``).
"""

from __future__ import annotations

import sys

from poetjax.run import session


def main(method: str, argv=None):
    """``python -m experiments.<method> ARGV``: returns the run directory."""
    return session.main(method, argv)


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1] if len(sys.argv) > 1 else "poet", sys.argv[2:])
