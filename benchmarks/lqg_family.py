"""The LQG baseline's own family on the full suite: how much the headline count depends on which member is the
baseline.

    python benchmarks/lqg_family.py REFERENCE [--r-input 0.003 0.2 ...] [--workers 2] [--json]

REFERENCE is a `wadc evaluate` folder with the rows of `pss`, `conv-wac`, `conv-wac-mc`, `lqr` (and, if present,
`wac`). Each member, the LQG redesigned with another input weight (``design_lqg(r_input=...)``; the baseline is
designed on the critic's own R = 0.05), runs the whole suite under its own latency schedule, as the baseline does.
Printed: each member's count against the best other baseline and its geometric-mean IAE over PSS alone's (the
suite's own summary, the member added as a controller), and the matrix of "row better than column in N runs"
among the members, `lqr` and `wac`. The members are looked at on the test suite, so none of them is a baseline;
the point is the yardstick (docs/critic-experiments.md, session 15): the counts of "most runs" can cycle.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

from wadc.studies.evaluate import RUN_KEY, Evaluation, _better, evaluate, summarise


def member_rows(r_input: float, workers: int) -> list[dict]:
    from wadc.control.lqr import design_lqg
    from wadc.studies.paper import Study
    from wadc.studies.runner import Runner
    study = Study()
    b = study.baselines
    b._lqg = design_lqg(study.system, study.pmu, model=b.model, r_input=r_input)
    with Runner(n_workers=workers) as runner:
        ev = evaluate(controllers=["lqr"], study=study, runner=runner)
    return [dict(r, controller=f"lqr@{r_input:g}") for r in ev.rows]


def pairwise(rows: list[dict], keys: list[str]) -> dict[str, dict[str, int]]:
    by_run: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        by_run.setdefault(tuple(r[k] for k in RUN_KEY), {})[r["controller"]] = r
    return {a: {b: sum(_better(p[a], p[b]) for p in by_run.values() if a in p and b in p)
                for b in keys if b != a} for a in keys}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("reference", type=Path, help="a wadc evaluate folder (runs.parquet)")
    ap.add_argument("--r-input", type=float, nargs="+", default=[0.003, 0.0125, 0.2, 1.0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    path = args.reference / "runs.parquet"
    if not path.is_file():
        sys.exit(f"error: {path}: no such file (give a folder written by wadc evaluate)")
    ref = pd.read_parquet(path)
    need = {"pss", "conv-wac", "conv-wac-mc", "lqr"} - set(ref.controller)
    if need:
        sys.exit(f"error: {path} has no rows of {', '.join(sorted(need))}")
    keep = [k for k in ("pss", "conv-wac", "conv-wac-mc", "lqr", "wac") if k in set(ref.controller)]
    rows = ref[ref.controller.isin(keep)].to_dict("records")
    members = []
    for r in args.r_input:
        rows += member_rows(r, args.workers)
        members.append(f"lqr@{r:g}")
    controllers = keep + members
    s = summarise(Evaluation(rows, {}, controllers, 0.0, args.workers, 0.0))["controllers"]
    mat = pairwise(rows, [k for k in controllers if k not in ("pss", "conv-wac", "conv-wac-mc")])
    out = {"members": {k: {f: s[k][f] for f in ("runs", "better_than_pss", "better_than_best_baseline",
                                                 "geomean_iae_ratio_to_pss", "geomean_iae_ratio_to_best_baseline")}
                       for k in keep[3:] + members},
           "row_better_than_column": mat}
    if args.json:
        print(json.dumps(out))
        return 0
    print("controller      better than best other baseline   geomean IAE / PSS   geomean IAE / best other")
    for k, v in out["members"].items():
        print(f"{k:15s} {v['better_than_best_baseline']:>4}/{v['runs']:<28} {v['geomean_iae_ratio_to_pss']:<19.3f} "
              f"{v['geomean_iae_ratio_to_best_baseline']:.3f}")
    names = list(mat)
    print("\nrow better than column (runs, of those both ran; the suite's 1 % margin)")
    print(" " * 12 + "".join(f"{n:>12}" for n in names))
    for a in names:
        print(f"{a:12s}" + "".join(f"{'-' if a == b else mat[a][b]:>12}" for b in names))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
