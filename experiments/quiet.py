"""The programs' silencing of known third-party noise: ``poetjax.quiet`` (kept importable here)."""

from poetjax.quiet import WARP_LINES, is_program, third_party_warnings  # noqa: F401
