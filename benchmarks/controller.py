"""Cost of the adaptive-critic controller per PMU frame, learning updates included.

    python benchmarks/controller.py --json

Feeds a pre-trained-size controller (Table I networks) with wide-area states and times ``act`` with
online learning on (identifier, critic and action updates every frame), HDP and DHP. Medians of
--frames calls. Target (issue 4): at most 0.2 ms per frame.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from wadc.control.acd import ACDConfig, AdaptiveCriticWAC
from wadc.measurements.pmu import WideAreaState


def per_frame(mode: str, frames: int) -> float:
    ctrl = AdaptiveCriticWAC(ACDConfig(mode=mode, seed=0))
    rng = np.random.default_rng(0)
    times = []
    for k in range(frames + 10):
        st = WideAreaState(k / 60, k / 60, rng.normal(size=4) * 1e-3, rng.normal(size=2) * 1e-3, {})
        t0 = time.perf_counter()
        ctrl.act(st)
        if k >= 10:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--frames", type=int, default=5000)
    args = ap.parse_args()
    out = {f"{mode}_ms_per_frame": per_frame(mode, args.frames) * 1e3 for mode in ("hdp", "dhp")}
    print(json.dumps(out) if args.json else "\n".join(f"{k:25s} {v:.4f}" for k, v in out.items()))


if __name__ == "__main__":
    main()
