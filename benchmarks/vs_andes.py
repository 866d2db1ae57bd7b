"""wadc against ANDES on ANDES's kundur_full case, measured in the same run, and the wind system.

    python benchmarks/vs_andes.py --json

Wind: wadc's kundur-wind case 2 (bolted 300 ms fault at bus 13), 10 s stepped in 20 ms intervals:
wall time and real-time factor; ANDES's own kundur_wtdta1.xlsx wind case (type-3 chain in place of G4,
its built-in events), 20 s continuous and stepped, for scale (not the same system).

Disturbance: three-phase fault at bus 8 (xf = 1e-4 pu) from 1.0 to 1.1 s, 20 s simulated.
(a) continuous: one call; (b) stepped: 20 ms control intervals with an input changed at every interval
(ANDES: TGOV1 paux0 of G1, resumed with a growing tf; wadc: ``G1.gov.paux`` through ``Simulator.set``).
Wall times are medians over --repeats; ANDES's load/power-flow time and wadc's build time are reported
apart from the simulation. Accuracy: max |omega_G1 - reference| over the run divided by the peak speed
deviation, against an ANDES run with a 1/480 s step (an independent fine reference).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

CASE = "kundur/kundur_full.xlsx"
T_END = 20.0
INTERVAL = 0.02


def stepped_wall(sim, t_end: float, channel: str) -> float:
    """Wall time of running sim to t_end in control intervals, setting an input at every interval."""
    n = int(round(t_end / INTERVAL))
    t1 = time.perf_counter()
    for k in range(1, n + 1):
        sim.advance(k * INTERVAL)
        sim.set(channel, 0.0)
    return time.perf_counter() - t1


def andes_system(andes, tstep: float | None = None):
    ss = andes.load(andes.get_case(CASE), setup=False, no_output=True, default_config=True)
    ss.add("Fault", {"bus": 8, "tf": 1.0, "tc": 1.1, "xf": 1e-4, "rf": 0.0})
    ss.setup()
    ss.Toggle.u.v[:] = 0
    ss.PFlow.run()
    ss.TDS.config.no_tqdm = 1
    if tstep is not None:
        ss.TDS.config.tstep = tstep
    return ss


def andes_continuous(andes, tstep=None):
    ss = andes_system(andes, tstep)
    ss.TDS.config.tf = T_END
    t0 = time.perf_counter()
    ss.TDS.run()
    wall = time.perf_counter() - t0
    ts = ss.dae.ts
    return wall, ts.t, ts.x[:, ss.GENROU.omega.a[0]]


def andes_stepped(andes):
    ss = andes_system(andes)
    n = int(round(T_END / INTERVAL))
    t0 = time.perf_counter()
    for k in range(1, n + 1):
        ss.TDS.config.tf = k * INTERVAL
        ss.TDS.run()
        ss.TGOV1.paux0.v[0] = 0.0
    return time.perf_counter() - t0


def wadc_runs(step: float):
    from wadc.case.loader import case_from_dict
    from wadc.io.andes_import import import_andes
    from wadc.sim.events import BusFault
    from wadc.sim.simulator import Simulator
    from wadc.sim.system import build_system

    import andes
    t0 = time.perf_counter()
    system = build_system(case_from_dict(import_andes(andes.get_case(CASE)), "kundur_full"))
    build = time.perf_counter() - t0

    def continuous():
        sim = Simulator(system, step=step)
        sim.add(BusFault(8, 1.0, 1.1, 0.0, 1e-4))
        t1 = time.perf_counter()
        sim.advance(T_END)
        wall = time.perf_counter() - t1
        res = sim.results()
        return wall, res.t, res["GENROU_1.omega"]

    def stepped():
        sim = Simulator(system, step=step)
        sim.add(BusFault(8, 1.0, 1.1, 0.0, 1e-4))
        return stepped_wall(sim, T_END, "GENROU_1.gov.paux")

    t1 = time.perf_counter()
    continuous()
    first = time.perf_counter() - t1

    def call_overhead():
        """Median cost of advance() to the current time plus one get and one set: the stepping interface
        itself, without integration work."""
        sim = Simulator(system, step=step)
        ts = []
        for _ in range(20000):
            t0 = time.perf_counter()
            sim.advance(sim.t)
            sim.get("GENROU_1.omega")
            sim.set("GENROU_1.gov.paux", 0.0)
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts)
    return system, build, first, continuous, stepped, call_overhead


def wind_runs(repeats: int, step: float):
    import andes

    from wadc.case.loader import load_case
    from wadc.sim.scenario import add_scenario
    from wadc.sim.simulator import Simulator
    from wadc.sim.system import build_system
    case = load_case("kundur-wind")
    system = build_system(case)
    t_end = 10.0

    def wadc_stepped():
        sim = Simulator(system, step=step)
        add_scenario(sim, case, "case2-fault")
        return stepped_wall(sim, t_end, "WF.dp_wac")

    def andes_wind(stepped: bool):
        ss = andes.load(andes.get_case("kundur/kundur_wtdta1.xlsx"), no_output=True, default_config=True)
        ss.PFlow.run()
        ss.TDS.config.no_tqdm = 1
        t1 = time.perf_counter()
        if stepped:
            for k in range(1, int(round(T_END / INTERVAL)) + 1):
                ss.TDS.config.tf = k * INTERVAL
                ss.TDS.run()
        else:
            ss.TDS.config.tf = T_END
            ss.TDS.run()
        return time.perf_counter() - t1

    wadc_stepped()
    w = [wadc_stepped() for _ in range(repeats)]
    a_c = [andes_wind(False) for _ in range(max(1, repeats // 2))]
    a_s = [andes_wind(True) for _ in range(max(1, repeats // 2))]
    med = statistics.median
    return {
        "wadc_kundur_wind_case2_10s_stepped_s": med(w),
        "wadc_kundur_wind_real_time_factor": t_end / med(w),
        "wadc_kundur_wind_per_interval_ms": med(w) / (t_end / INTERVAL) * 1e3,
        "andes_wtdta1_20s_continuous_s": med(a_c),
        "andes_wtdta1_20s_stepped_s": med(a_s),
        "andes_wtdta1_per_interval_ms": med(a_s) / (T_END / INTERVAL) * 1e3,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one line of JSON")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--step", type=float, default=0.005, help="wadc integration step, s")
    ap.add_argument("--no-wind", action="store_true", help="skip the wind-system timings")
    args = ap.parse_args()

    import andes
    andes.config_logger(stream_level=40)

    _, build, first, wc, ws, overhead = wadc_runs(args.step)
    w_cont, w_step, a_cont, a_step = [], [], [], []
    for _ in range(args.repeats):
        wall, tw, omw = wc()
        w_cont.append(wall)
        w_step.append(ws())
        wall_a, ta, oma = andes_continuous(andes)
        a_cont.append(wall_a)
        a_step.append(andes_stepped(andes))
    _, tr, omr = andes_continuous(andes, tstep=1 / 480)
    peak = np.abs(omr - 1).max()
    err_w = float(np.abs(np.interp(tr, tw, omw) - omr).max() / peak)
    err_a = float(np.abs(np.interp(tr, ta, oma) - omr).max() / peak)

    med = statistics.median
    out = {
        "case": "kundur_full", "disturbance": "bus 8 fault 1.0-1.1 s", "t_end_s": T_END,
        "interval_s": INTERVAL, "repeats": args.repeats,
        "wadc_step_s": args.step, "andes_step_s": 1 / 30,
        "andes_continuous_s": med(a_cont), "wadc_continuous_s": med(w_cont),
        "speedup_continuous": med(a_cont) / med(w_cont),
        "andes_stepped_s": med(a_step), "wadc_stepped_s": med(w_step),
        "speedup_stepped": med(a_step) / med(w_step),
        "andes_per_interval_ms": med(a_step) / (T_END / INTERVAL) * 1e3,
        "wadc_per_interval_ms": med(w_step) / (T_END / INTERVAL) * 1e3,
        "wadc_build_s": build, "wadc_first_run_s_incl_jit_or_cache_load": first,
        "wadc_stepping_call_overhead_us": overhead() * 1e6,
        "omega_error_vs_fine_andes": {"wadc": err_w, "andes_default": err_a},
    }
    if not args.no_wind:
        out["wind"] = wind_runs(args.repeats, args.step)
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:45s} {v}")


if __name__ == "__main__":
    main()
