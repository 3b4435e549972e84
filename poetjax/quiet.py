"""Known third-party noise silenced at the programs' start (never in the library or the tests, so
a test still sees every warning).

* mujoco's MJX prints ``Failed to import warp: ...`` / ``Failed to import mujoco_warp: ...`` to
  stdout when it is imported without NVIDIA Warp (an optional GPU backend poetjax does not use);
  the import is done once here with those two lines dropped (any other output is passed on).
* brax's ``mjcf.load`` warns (UserWarning) on every model load that brax is not actively
  maintained; poetjax uses brax's generalized kinematics on purpose (docs/design.md).
* jaxopt, which brax imports, warns (DeprecationWarning) that it is no longer maintained.
"""

from __future__ import annotations

import contextlib
import io
import sys
import warnings

WARP_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")
_done = False


def is_program() -> bool:
    """Whether this process is one of the programs (``python -m experiments.*``), not a test or a
    notebook calling ``main``."""
    main = sys.modules.get("__main__")
    return getattr(getattr(main, "__spec__", None), "name", "").startswith("experiments.")


def third_party_warnings(force: bool = False) -> None:
    """In a program (``is_program``), or anywhere with ``force`` (the notebooks): install the
    filters and import MJX with its warp lines dropped (idempotent). Elsewhere nothing."""
    global _done
    if _done or not (force or is_program()):
        return
    _done = True
    warnings.filterwarnings("ignore", message=r"Brax System, piplines and environments are not "
                            r"actively being maintained", category=UserWarning)
    warnings.filterwarnings("ignore", message=r"JAXopt is no longer maintained",
                            category=DeprecationWarning)
    if "mujoco.mjx" in sys.modules:
        return
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            import mujoco.mjx  # noqa: F401 - imported for its side effect (the prints) only
    except ImportError:
        pass
    finally:
        rest = [line for line in buf.getvalue().splitlines(keepends=True)
                if not line.startswith(WARP_LINES)]
        sys.stdout.write("".join(rest))
