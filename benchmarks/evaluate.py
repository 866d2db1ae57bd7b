"""Wall time of the ``wadc evaluate`` suite with 1 and with N local Dask workers.

    python benchmarks/evaluate.py --json [--weights DIR] [--controllers a,b] [--workers 1,2] [--out DIR]

Runs the whole suite (docs/evaluate.md gives its size) once per worker count on a fresh local cluster,
and reports for each: wall time, simulations, simulated seconds per wall second; the rows of the runs
are compared between worker counts (they must agree: every task is seeded from its own description).
With --out the evaluation of the last worker count is written there (runs.parquet, summary.md, ...).
Without --weights the controllers that need trained weights are skipped (training is timed by
``wadc train``, not here).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

from wadc.studies import evaluate as E
from wadc.studies.paper import Study
from wadc.studies.runner import Runner


def _same(a: list[dict], b: list[dict]) -> bool:
    for ra, rb in zip(a, b):
        for k, v in ra.items():
            if k == "wall_s":
                continue
            w = rb[k]
            if isinstance(v, float) and math.isnan(v):
                if not (isinstance(w, float) and math.isnan(w)):
                    return False
            elif v != w:
                return False
    return len(a) == len(b)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true", help="the reduced suite (a smoke test of this script)")
    ap.add_argument("--workers", default="1,2", help="worker counts to time, comma-separated")
    ap.add_argument("--controllers", default=None, help="controller keys (default: every registered one)")
    ap.add_argument("--weights", type=Path, default=None, help="folder of trained weights (wadc train)")
    ap.add_argument("--out", type=Path, default=None, help="write the last evaluation here")
    args = ap.parse_args()
    keys = args.controllers.split(",") if args.controllers else None
    study = Study()
    with tempfile.TemporaryDirectory() as scratch:
        notes, _ = E.prepare_controllers(study, list(keys or E.registered_controllers()), args.weights, 0, args.quick,
                                         Path(scratch), lambda m: None) if args.weights else ([], None)
    study.pod    # designed once, before the clock starts, as `wadc evaluate` does when probing controllers
    report: dict = {"suite_cases": len(E.suite(args.quick)), "runs": {}}
    last = prev = None
    for n in [int(x) for x in args.workers.split(",")]:
        t0 = time.perf_counter()
        with Runner(n_workers=n) as runner:
            runner.workers          # starts the cluster
            t_up = time.perf_counter() - t0
            ev = E.evaluate(keys, quick=args.quick, runner=runner, study=study)
        wall = time.perf_counter() - t0
        sims = int(round(ev.simulated_s / (E.T_END_QUICK if args.quick else E.T_END)))
        report["runs"][str(n)] = {"workers": ev.workers, "wall_s": round(wall, 1), "cluster_start_s": round(t_up, 1),
                                  "rows": len(ev.rows), "simulations": sims, "simulated_s": ev.simulated_s,
                                  "simulated_s_per_wall_s": round(ev.simulated_s / wall, 2),
                                  "median_task_s": round(sorted(r["wall_s"] for r in ev.rows)[len(ev.rows) // 2], 3)}
        if prev is not None:
            report["runs"][str(n)]["rows_identical_to_previous"] = _same(prev.rows, ev.rows)
        prev = last = ev
    report["controllers"] = last.controllers
    report["skipped"] = last.skipped
    ns = list(report["runs"])
    if len(ns) > 1:
        report["speedup"] = round(report["runs"][ns[0]]["wall_s"] / report["runs"][ns[-1]]["wall_s"], 2)
    if args.out is not None:
        summary = E.write(last, args.out, notes, force=True)
        report["headline"] = {k: {f: p[f] for f in ("runs", "better_than_pss", "better_than_best_baseline",
                                                     "unstable")} for k, p in summary["controllers"].items()}
    print(json.dumps(report) if args.json else json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
