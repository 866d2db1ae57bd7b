"""The adaptive critic against PSS alone, the conventional WAC, the teacher law and its own initialisation on
held-out disturbances of the training sampler (never trained on), across communication conditions.

    python benchmarks/acd_heldout.py --weights out/reproduce/weights --n 12 --json

Communication: latency 50, 150, 300, 500 ms (10 frames of jitter-free delay at 60 frames/s) and 300 ms with
10 % frame loss; the supervisor's stale limit is set 0.1 s above the latency so the controllers act, with the
harm detector on. Metric: IAE of omega_31 over 10 s, as a ratio to PSS alone on the same disturbance; also
the inter-area damping ratio (log decrement of successive peaks of omega_31) where it is measurable.
Until `wadc evaluate` (issue 7) is merged this is the acd helper's own yardstick; it is not a substitute.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
from pathlib import Path

import numpy as np

from wadc.control.acd import AdaptiveCriticWAC, TeacherLaw
from wadc.control.loop import NoWideArea, Supervisor, run_closed_loop
from wadc.control.pod import ConventionalWAC, design_pod
from wadc.control.training import SystemCache, sample_disturbances
from wadc.errors import SimulationDiverged
from wadc.measurements.pmu import PMUConfig
from wadc.sim.simulator import Simulator

CONDITIONS = [(0.05, 0.0), (0.15, 0.0), (0.3, 0.0), (0.3, 0.1), (0.5, 0.0)]


def peaks_damping(t: np.ndarray, y: np.ndarray) -> float:
    """Damping ratio from the log decrement of successive positive peaks (nan if fewer than three)."""
    k = np.flatnonzero((y[1:-1] > y[:-2]) & (y[1:-1] >= y[2:]) & (y[1:-1] > 0.05 * np.abs(y).max())) + 1
    if k.size < 3:
        return float("nan")
    d = np.log(y[k[:-1]] / y[k[1:]]).mean()
    return float(d / np.sqrt(4 * np.pi ** 2 + d * d))


def run(system, dist, ctrl, latency, loss, seed):
    sim = Simulator(system, step=1 / 240)
    sim.add(*dist.events())
    sup = Supervisor(stale_after=latency + 0.1)
    try:
        log = run_closed_loop(sim, ctrl, 10.0, pmu=PMUConfig(latency=latency, loss=loss, seed=seed), supervisor=sup)
    except SimulationDiverged:
        return float("inf"), float("nan"), ["diverged"]
    res = sim.results()
    keep = np.concatenate([[True], np.diff(res.t) > 0])
    t, w = res.t[keep], (res["G1.omega"] - res["G3.omega"])[keep]
    after = t > dist.t0 + dist.duration + 0.5
    return float(np.trapezoid(np.abs(w), t)), peaks_damping(t[after], w[after] - w[after].mean()), log.fallbacks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, required=True)
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--seed", type=int, default=424242)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cache = SystemCache()
    ctrls = {"teacher": TeacherLaw()}
    for key in ("wac", "wac-scratch", "wac-dhp"):
        path = args.weights / f"{key}.npz"
        if path.exists():
            ctrls[key] = AdaptiveCriticWAC.load(path)
    frozen = copy.deepcopy(ctrls["wac"])
    frozen.learning = False
    ctrls["wac-frozen"] = frozen
    pod = design_pod(cache.get(12.0, 1.0), actuator="WF.dp_wac", signal="G1.omega - G3.omega", target_damping=0.25)
    dists = sample_disturbances(args.n, args.seed)
    table: dict = {}
    for latency, loss in CONDITIONS:
        cond = f"{latency * 1e3:.0f}ms/{loss * 100:.0f}%"
        rows: dict[str, list] = {}
        for i, d in enumerate(dists):
            system = cache.get(d.wind, d.load)
            base, _, _ = run(system, d, NoWideArea(), latency, loss, i)
            cands = {**ctrls, "conv-wac": ConventionalWAC(pod, 1 / 60)}
            for key, c in cands.items():
                iae, zeta, fb = run(system, d, copy.deepcopy(c), latency, loss, i)
                rows.setdefault(key, []).append((iae / base, zeta, len(fb)))
        table[cond] = {k: {"median_iae_vs_pss": statistics.median(r[0] for r in v),
                           "worst_iae_vs_pss": max(r[0] for r in v),
                           "better_than_pss": sum(r[0] < 1 for r in v), "runs": len(v),
                           "median_zeta_peaks": float(np.nanmedian([r[1] for r in v])),
                           "runs_with_fallback": sum(r[2] > 0 for r in v)} for k, v in rows.items()}
    if args.json:
        print(json.dumps(table, indent=1))
    else:
        for cond, per in table.items():
            print(cond)
            for k, m in per.items():
                print(f"  {k:12s} IAE/PSS median {m['median_iae_vs_pss']:.3f} worst {m['worst_iae_vs_pss']:.3f} "
                      f"better {m['better_than_pss']}/{m['runs']} zeta {m['median_zeta_peaks']:.3f} "
                      f"fallback {m['runs_with_fallback']}")


if __name__ == "__main__":
    main()
