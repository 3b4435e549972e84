"""Command-line runner shared by ``python -m experiments.{poet,rri,static}``.

Usage::

    python -m experiments.poet --preset quick --seed 1 --out runs/poet-quick-1
    python -m experiments.poet --resume runs/poet-quick-1          # continue after a crash / kill
    python -m experiments.poet --preset smoke --evaluation stand-in --out runs/look  # seconds

The flags are ``poetjax.run.flags`` (``--help``); the program parses them and calls
``poetjax.train`` with them (``poetjax.run.train.main``), which checks them, runs and prints the
progress lines.
"""

from __future__ import annotations

import sys

from poetjax.run import train


def main(method: str, argv=None):
    """``python -m experiments.<method> ARGV``: returns the run directory."""
    return train.main(method, argv)


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1] if len(sys.argv) > 1 else "poet", sys.argv[2:])
