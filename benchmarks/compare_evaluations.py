"""Two `wadc evaluate` folders compared run by run: which controllers' results changed, and how.

    python benchmarks/compare_evaluations.py OLD NEW [--controller lqr] [--against lqr --proposed wac]

For every controller in both: the runs they share (same disturbance, operating point and communication
condition), how many give the same IAE of omega_31 (to 1e-9 relative), the median NEW / OLD ratio and the
unstable counts. For ``--controller``: the NEW / OLD ratio by latency and the runs better / worse by the
suite's 1 % margin. For ``--proposed`` against ``--against``: better / worse counts in each folder. Used in
docs/evaluate.md (session 13) to show that a change moved one controller's results and no other's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from wadc.studies.evaluate import MARGIN, RUN_KEY

RUN = list(RUN_KEY)          # one run: disturbance, operating point, communication condition


def rows(folder: Path) -> pd.DataFrame:
    path = folder / "runs.parquet"
    if not path.is_file():
        sys.exit(f"error: {path}: no such file (give folders written by wadc evaluate)")
    return pd.read_parquet(path)


def shared(old: pd.DataFrame, new: pd.DataFrame, key: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    a = old[old.controller == key].set_index(RUN)
    b = new[new.controller == key].set_index(RUN)
    common = a.index.intersection(b.index)
    return a.loc[common], b.loc[common]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--controller", default=None, help="show this controller's changes by latency")
    ap.add_argument("--proposed", default="wac")
    ap.add_argument("--against", default="lqr")
    args = ap.parse_args(argv)
    old, new = rows(args.old), rows(args.new)
    print(f"{'controller':16s} {'runs':>5s} {'same IAE':>9s} {'median new/old':>15s} {'unstable old/new':>17s}")
    for key in sorted(set(old.controller) & set(new.controller)):
        a, b = shared(old, new, key)
        ratio = b["iae_omega31"] / a["iae_omega31"]
        same = np.isclose(a["iae_omega31"], b["iae_omega31"], rtol=1e-9, atol=0.0)
        print(f"{key:16s} {len(a):5d} {int(same.sum()):9d} {np.nanmedian(ratio):15.4f} "
              f"{int((~a['stable']).sum()):8d} / {int((~b['stable']).sum())}")
    if args.controller:
        a, b = shared(old, new, args.controller)
        r = (b["iae_omega31"] / a["iae_omega31"]).rename("ratio").reset_index()
        r["better"], r["worse"] = r.ratio <= 1 - MARGIN, r.ratio >= 1 + MARGIN
        print(f"\n{args.controller}: NEW / OLD IAE by latency")
        print(r.groupby("latency_s").agg(runs=("ratio", "size"), median=("ratio", "median"), min=("ratio", "min"),
                                         max=("ratio", "max"), better=("better", "sum"), worse=("worse", "sum")))
        if "latency_gain" in b:
            print(b.groupby("latency_s")["latency_gain"].median().rename("latency schedule's gain (NEW)"))
    print(f"\n{args.proposed} against {args.against} (IAE ratio, margin {MARGIN:.0%})")
    for name, df in (("old", old), ("new", new)):
        p = df[df.controller == args.proposed].set_index(RUN)["iae_omega31"]
        q = (p / df[df.controller == args.against].set_index(RUN)["iae_omega31"].reindex(p.index)).dropna()
        if q.empty:
            print(f"  {name}: no shared runs")
            continue
        print(f"  {name}: better {int((q <= 1 - MARGIN).sum())}, worse {int((q >= 1 + MARGIN).sum())} of "
              f"{len(q)}, median {q.median():.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
