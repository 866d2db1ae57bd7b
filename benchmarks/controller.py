"""Cost of the adaptive-critic controller per PMU frame, learning updates included, at every frame age.

    python benchmarks/controller.py --json

Feeds a controller of kundur-wind's size (Table I hidden sizes, information state with the default 11 delay taps) with
wide-area states of a fixed frame age and times ``act`` with online learning on (identifier, critic and action
updates at every decision, the action step through the ``online_horizon``-decision identifier rollout that
predicts to the present at every step; one compiled kernel), HDP (its default: no online action step), HDP with
the action step, DHP, and HDP with the aligned identifier (``id_align`` 6, 16 taps: session 18's recipe). The cost grows with the frame age (the prediction to the present rolls the identifier
age / 50 ms steps, up to the taps: 11, or 16), so every age of the critics' reach is measured: 0-850 ms, every
50 ms by default (with 11 taps the reach is 0.6 s and older frames are silent).
The first 30 frames of each run (numba's cache load or compilation) are not timed. Reports, per controller and
age, the median per decision (every ``decide_every`` = 3 frames: the call that learns and decides) and the mean
per frame (all calls), the worst median over the ages, and the load average (2 cores shared: times are noisy,
compare within one run). Target (issue 8): at most 0.2 ms per decision.

``--closed-loop`` times the same ``act`` calls inside closed-loop runs instead (kundur-wind, case2-fault, ``--t-end`` 20 s,
simulator step 1/240 s, stale limit 1 s, harm detector off, frames of the given ages): between two decisions the
simulator runs and evicts the controller's weights and code from the caches, which the back-to-back calls above
keep warm, so these are the higher, in-service numbers.

``--digest`` instead runs each controller through fixed online episodes (900 frames, weights scaled up so that
every network moves; frame ages sweeping 0-0.37 s, and constant at 0, 133, 300 and 347 ms; 10 % of frames lost,
which ages the newest frame by one period) and prints a SHA-256 of the weights and outputs at the end: two
builds of the compiled update that do the same arithmetic give the same digest (run it on both commits).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import time

import numpy as np

from wadc.control.acd import ACDConfig, AdaptiveCriticWAC
from wadc.measurements.pmu import WideAreaState

# name: ACDConfig fields besides seed 0. hdp_aligned: the aligned identifier of session 18 (id_align 6) with the 16
# taps it was trained with (the prediction to the present rolls up to 16 steps, its reach 0.85 s)
CONTROLLERS = (("hdp", dict(mode="hdp")), ("hdp_action_step", dict(mode="hdp", lr_action=0.002)),
               ("dhp", dict(mode="dhp")), ("hdp_aligned", dict(mode="hdp", id_align=6, u_taps=16)))
TARGET_MS = 0.2


def timings(config: dict, frames: int, age: float = 0.05) -> tuple[float, float]:
    """(median s per decision, mean s per frame) of ``act`` with online learning on, frames ``age`` s old
    (``config``: ACDConfig fields; without lr_action the mode's default, which for HDP has no online action step)."""
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=0, **config))
    rng = np.random.default_rng(0)
    decide, every = [], []
    for k in range(frames + 30):
        st = WideAreaState(k / 60, k / 60 - age, rng.normal(size=4) * 1e-3, rng.normal(size=2) * 1e-3, {})
        t0 = time.perf_counter()
        ctrl.act(st)
        dt = time.perf_counter() - t0
        if k >= 30:
            every.append(dt)
            if k % ctrl.config.decide_every == 0:
                decide.append(dt)
    return statistics.median(decide), statistics.fmean(every)


EPISODE_AGES = {"sweep": lambda k: 0.36 * (k % 300) / 300 + 0.0123 * (k % 7) / 7, "0ms": lambda k: 0.0,
                "133ms": lambda k: 0.1333, "300ms": lambda k: 0.3, "347ms": lambda k: 0.347}


def episode_digest(config: dict, frames: int = 900) -> str:
    """SHA-256 of the weights and the outputs after the online episodes of ``--digest``. Learning on R itself
    (``R_train`` None), so that the digest compares the arithmetic of codes from before and after session 6's
    learning weight (whose default changes what is learnt, not how it is computed)."""
    h = hashlib.sha256()
    for name, age_of in EPISODE_AGES.items():
        ctrl = AdaptiveCriticWAC(ACDConfig(seed=0, **config,
                                           **({"R_train": None} if "R_train" in ACDConfig.__dataclass_fields__ else {})))
        for net in (ctrl.identifier, ctrl.action, ctrl.critic):
            net.W2 *= 10.0
        rng = np.random.default_rng(0)
        for k in range(frames):
            age = age_of(k) + (1 / 60 if rng.random() < 0.1 else 0.0)
            st = WideAreaState(k / 60, k / 60 - age, rng.normal(size=4) * 2e-3, rng.normal(size=2) * 2e-3, {})
            h.update(np.ascontiguousarray(ctrl.act(st), dtype=float).tobytes())
        for v in ctrl.state_dict().values():
            h.update(np.ascontiguousarray(v, dtype=float).tobytes())
    return h.hexdigest()


def closed_loop_timing(config: dict, age: float, t_end: float = 20.0) -> float:
    """Median s per decision of ``act`` inside a closed-loop run of case2-fault with frames ``age`` s old."""
    from wadc.case.loader import load_case
    from wadc.control.loop import Supervisor, run_closed_loop
    from wadc.measurements.pmu import PMUConfig
    from wadc.sim.scenario import add_scenario
    from wadc.sim.simulator import Simulator
    from wadc.sim.system import build_system

    system = build_system(load_case("kundur-wind"))
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=0, **config))
    times: list[float] = []
    act = ctrl.act

    def timed(state):
        decides = ctrl.calls % ctrl.config.decide_every == 0 and ctrl.decisions >= 1
        t0 = time.perf_counter()
        u = act(state)
        if decides:
            times.append(time.perf_counter() - t0)
        return u

    ctrl.act = timed
    sim = Simulator(system, step=1 / 240)
    add_scenario(sim, system.case, "case2-fault")
    run_closed_loop(sim, ctrl, t_end, pmu=PMUConfig(latency=age), supervisor=Supervisor(stale_after=1.0, harm=None))
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--frames", type=int, default=1500, help="timed frames per controller and age")
    ap.add_argument("--ages", type=float, nargs="+", default=[0.05 * i for i in range(18)],
                    help="frame ages in s (default 0, 0.05, ..., 0.85: the critic's reach with 16 taps; with 11 "
                         "it is 0.6 s, and older frames cost it nothing)")
    ap.add_argument("--digest", action="store_true", help="digest of fixed online episodes instead of timings")
    ap.add_argument("--closed-loop", action="store_true", help="time act inside closed-loop runs of case2-fault")
    ap.add_argument("--t-end", type=float, default=20.0, help="closed-loop run length, s")
    args = ap.parse_args()
    if args.digest:
        digests = {name: episode_digest(config) for name, config in CONTROLLERS}
        print(json.dumps(digests) if args.json else "\n".join(f"{k:16s} {v}" for k, v in digests.items()))
        return
    if args.frames < 3 or not args.ages or min(args.ages) < 0 or not args.t_end > 2.0:
        ap.error("--frames must be at least 3, --ages non-negative and --t-end above 2 s (the fault is at 1 s)")
    load = os.getloadavg()[0]
    out: dict = {"ages_ms": [round(a * 1e3, 3) for a in args.ages], "target_ms_per_decision": TARGET_MS}
    for name, _ in CONTROLLERS:
        out[name] = {"ms_per_decision": [], "ms_per_frame": []}
    out["closed_loop"] = args.closed_loop
    for age in args.ages:               # controllers alternate within each age: same load for all
        for name, config in CONTROLLERS:
            if args.closed_loop:            # only the decisions are timed there
                d, f = closed_loop_timing(config, age, args.t_end), None
            else:
                d, f = timings(config, args.frames, age)
            out[name]["ms_per_decision"].append(d * 1e3)
            out[name]["ms_per_frame"].append(None if f is None else f * 1e3)
    for name, _ in CONTROLLERS:
        out[name]["worst_ms_per_decision"] = max(out[name]["ms_per_decision"])
    out["load_average"] = [round(load, 2), round(os.getloadavg()[0], 2)]       # at the start and the end
    if args.json:
        print(json.dumps(out))
        return
    print(f"median ms per decision by frame age{' in closed-loop runs' if args.closed_loop else ''} (load average {out['load_average'][0]} -> "
          f"{out['load_average'][1]}; target {TARGET_MS} ms)")
    print(f"{'age ms':>16s} " + " ".join(f"{a:7.0f}" for a in out["ages_ms"]) + "   worst")
    for name, _ in CONTROLLERS:
        row = out[name]["ms_per_decision"]
        print(f"{name:>16s} " + " ".join(f"{v:7.4f}" for v in row) + f"  {max(row):7.4f}")


if __name__ == "__main__":
    main()
