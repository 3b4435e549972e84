"""The runner's ``--seeds`` in one fresh process (tests/test_scale.py): argv = a scratch directory.

Fake evaluation, smoke preset, budget 1200 (seeds 0 and 1 end at generations 14 and 13). Every
check is an assert; the last line printed is ``seeds checks passed``.
"""

import contextlib
import io
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from runhelpers import assert_same_files, records  # noqa: E402

from poetjax import runfiles  # noqa: E402
from poetjax.run import train  # noqa: E402

SMOKE = ["--preset", "smoke", "--evaluation", "stand-in", "--budget", "1200"]
base = Path(sys.argv[1])


def run(*flags) -> str:
    """train.main("poet", flags) with its output captured (and echoed)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        train.main("poet", list(flags))
    print(buf.getvalue(), end="")
    return buf.getvalue()


def same(a: Path, b: Path) -> None:
    assert (b / "morphologies.bin").exists()
    assert_same_files(a, b)
    assert runfiles.committed_steps(a) == runfiles.committed_steps(b), (a, b)


# reference: each seed alone
alone = base / "alone"
for s in (0, 1):
    run(*SMOKE, "--seed", str(s), "--out", str(alone / f"seed{s}"))

# 1. a batch of both seeds == each alone; seed 1 finishes a generation before seed 0
top = base / "batch"
out = run(*SMOKE, "--seeds", "0-1", "--out", str(top))
assert "2 seeds [0, 1] in one program" in out
assert "seeds 2 running" in out and "seeds 1 running" in out
assert json.loads((top / runfiles.SEEDS_FILE).read_text())["seeds"] == [0, 1]
assert [records(top / f"seed{s}")[-1]["generation"] for s in (0, 1)] == [14, 13]
for s in (0, 1):
    same(top / f"seed{s}", alone / f"seed{s}")

# 2. stopped at generation 8, seed 1's newest checkpoint damaged: the batch resumes at 6
top = base / "resumed"
run(*SMOKE, "--seeds", "0,1", "--out", str(top), "--generations", "8")
assert runfiles.committed_steps(top / "seed0") == [4, 6, 8]
next((top / "seed1" / "checkpoints" / "8").rglob("_METADATA")).write_text("{")
out = run("--resume", str(top), "--generations", "1000")  # the budget ends it
assert "checkpoint 8 refused" in out
assert "resumed" in out and "at generation 6" in out
for s in (0, 1):
    assert_same_files(top / f"seed{s}", alone / f"seed{s}")

# 3. every seed finished: nothing to do, nothing changed
before = records(top / "seed0")
assert "had already finished" in run("--resume", str(top))
assert records(top / "seed0") == before

# 4. one seed of a batch continues alone from its own run directory (the batch of case 1, so
# its programs are compiled already, as the lone runs' are)
single = base / "one"
run(*SMOKE, "--seeds", "0,1", "--out", str(single), "--generations", "5")
run("--resume", str(single / "seed1"), "--generations", "1000")
same(single / "seed1", alone / "seed1")
print("seeds checks passed")
