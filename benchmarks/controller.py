"""Cost of the adaptive-critic controller per PMU frame, learning updates included.

    python benchmarks/controller.py --json

Feeds a controller of kundur-wind's size (Table I hidden sizes, information state with 6 delay taps) with
wide-area states and times ``act`` with online learning on (identifier, critic and action updates at every
decision, the action step through the ``online_horizon``-decision identifier rollout; one compiled kernel),
HDP and DHP. The first 30 frames (numba's cache load or compilation) are not timed. Reports the median per decision (every ``decide_every`` = 3 frames: the call that
learns and decides) and per frame (all calls). Target (issue 8): at most 0.2 ms per decision.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from wadc.control.acd import ACDConfig, AdaptiveCriticWAC
from wadc.measurements.pmu import WideAreaState


def timings(mode: str, frames: int, lr_action: float | None = None) -> tuple[float, float]:
    """(median s per decision, mean s per frame) of ``act`` with online learning on (``lr_action`` None: the
    mode's default, which for HDP has no online action step)."""
    ctrl = AdaptiveCriticWAC(ACDConfig(mode=mode, seed=0, lr_action=lr_action))
    rng = np.random.default_rng(0)
    decide, every = [], []
    for k in range(frames + 30):
        st = WideAreaState(k / 60, k / 60 - 0.05, rng.normal(size=4) * 1e-3, rng.normal(size=2) * 1e-3, {})
        t0 = time.perf_counter()
        ctrl.act(st)
        dt = time.perf_counter() - t0
        if k >= 30:
            every.append(dt)
            if k % ctrl.config.decide_every == 0:
                decide.append(dt)
    return statistics.median(decide), statistics.fmean(every)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--frames", type=int, default=5000)
    args = ap.parse_args()
    out = {}
    for name, mode, lr in (("hdp", "hdp", None), ("hdp_action_step", "hdp", 0.002), ("dhp", "dhp", None)):
        d, f = timings(mode, args.frames, lr)
        out[f"{name}_ms_per_decision"] = d * 1e3
        out[f"{name}_ms_per_frame"] = f * 1e3
    print(json.dumps(out) if args.json else "\n".join(f"{k:25s} {v:.4f}" for k, v in out.items()))


if __name__ == "__main__":
    main()
