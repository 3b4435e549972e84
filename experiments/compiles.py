"""What a run compiles: tabulate a ``POETJAX_COMPILE_LOG`` ledger (poetjax.compile_log).

    POETJAX_COMPILE_LOG=/tmp/c.jsonl python -m experiments.static --preset smoke --out /tmp/r
    python -m experiments.compiles /tmp/c.jsonl [--top 20] [--json out.json]

Prints the number of processes, builds, distinct programs, XLA compiles and cache loads, the
seconds spent compiling and tracing, and the dearest programs.
"""

from __future__ import annotations

import argparse
import json

from poetjax import compile_log


def table(records: list[dict], top: int = 20) -> tuple[dict, list[dict], str]:
    """(totals, ``compile_log.summarise`` rows, markdown table of the ``top`` dearest programs) of
    a ledger's records."""
    per = compile_log.summarise(records)
    t = compile_log.totals(per)
    totals = {"processes": len({r["pid"] for r in records}), "builds": t["builds"],
              "programs": len(per), **{k: t[k] for k in ("compiles", "cache_hits", "compile_s",
                                                         "trace_lower_s")}}
    lines = ["| program | builds | compiles | cache loads | compile s | trace + lower s |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {s['program']} | {s['builds']} | {s['compiles']} | {s['cache_hits']} | "
              f"{s['compile_s']:.1f} | {s['trace_lower_s']:.1f} |" for s in per[:top]]
    return totals, per, "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ledger", help="a POETJAX_COMPILE_LOG file")
    ap.add_argument("--top", type=int, default=20, help="programs listed (dearest first)")
    ap.add_argument("--json", default=None, help="also write the totals and per-program rows here")
    ap.add_argument("--by-test", action="store_true",
                    help="group by the test that built each program (a ledger of the test suite)")
    a = ap.parse_args(argv)
    if a.top < 1:
        ap.error(f"--top must be >= 1, got {a.top}")
    records = compile_log.read(a.ledger)
    if a.by_test:  # the test's name as the program's: the dearest tests first
        records = [dict(r, program=r.get("test", "(outside a test)")) for r in records]
    totals, per, md = table(records, a.top)
    print(", ".join(f"{k} {v}" for k, v in totals.items()))
    print(md)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"totals": totals, "programs": per}, f, indent=1)
    return totals


if __name__ == "__main__":
    main()
