"""wadc against ANDES from Kundur to the 2,224-bus GB network, in the same run.

    python benchmarks/scale.py --json                 # all cases
    python benchmarks/scale.py --cases ieee39 npcc    # some

Per case (ANDES's own case files, imported through wadc's importer): a three-phase fault (xf = 1e-4 pu)
at the most connected bus without a generator from 1.0 to 1.1 s, the case's own events disabled, T s
simulated (10 s; --t-end). Reported: buses, states, wadc build time (import excluded, reported apart),
wall times of both engines (medians of --repeats; ANDES at its default step 1/30 s, wadc at 5 ms), the
ratio, ms per step, and the trajectory difference between the two: max |omega_wadc - omega_ANDES| over all
machines divided by the peak speed deviation, and the max rotor-angle difference (degrees, angles relative
to the first machine). ANDES's own step error at 1/30 s is part of that difference (a few % of the peak on
kundur_full); --andes-step 0.00833 compares against a finer ANDES run.

A case the importer cannot read is reported with the importer's list of what it cannot map.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

CASES = {
    "kundur_full": "kundur/kundur_full.xlsx",
    "ieee14": "ieee14/ieee14.json",
    "ieee39": "ieee39/ieee39_full.xlsx",
    "npcc": "npcc/npcc.xlsx",
    "EI_33": "ei/EI_33.xlsx",
    "GBnetwork": "GBnetwork/GBnetwork.xlsx",
}


#: fault buses fixed where the default would be a different study: kundur_full bus 8, as vs_andes.py;
#: GBnetwork bus 500 (a fault at the default bus 474 separates the GENCLS machines: ANDES stops at 2.3 s)
FAULT_BUS = {"kundur_full": 8, "GBnetwork": 500}


def fault_bus(ss, name: str) -> object:
    """The most connected bus without a generator (ties: first), as ANDES names it."""
    if name in FAULT_BUS:
        return FAULT_BUS[name]
    gen_buses = set(ss.PV.bus.v) | set(ss.Slack.bus.v)
    count: dict = {}
    for a, b in zip(ss.Line.bus1.v, ss.Line.bus2.v):
        for x in (a, b):
            count[x] = count.get(x, 0) + 1
    return max((b for b in ss.Bus.idx.v if b not in gen_buses), key=lambda b: (count.get(b, 0), -ss.Bus.idx.v.index(b)))


def machine_tracks(ss):
    """(names, omega columns, delta columns) of every synchronous machine in ANDES's state matrix."""
    names, om, de = [], [], []
    for mname in ("GENROU", "GENCLS"):
        m = getattr(ss, mname)
        if m.n:
            names += [str(n) for n in m.name.v]
            om += list(m.omega.a)
            de += list(m.delta.a)
    return names, om, de


def run_andes(andes, name: str, path: str, t_end: float, step: float | None):
    ss = andes.load(andes.get_case(path), setup=True, no_output=True, default_config=True)
    bus = fault_bus(ss, name)
    ss = andes.load(andes.get_case(path), setup=False, no_output=True, default_config=True)
    ss.add("Fault", {"bus": bus, "tf": 1.0, "tc": 1.1, "xf": 1e-4, "rf": 0.0})
    ss.setup()
    if ss.Toggle.n:
        ss.Toggle.u.v[:] = 0
    ss.PFlow.run()
    ss.TDS.config.tf = t_end
    ss.TDS.config.no_tqdm = 1
    if step is not None:
        ss.TDS.config.tstep = step
    t0 = time.perf_counter()
    ss.TDS.run()
    wall = time.perf_counter() - t0
    names, om, de = machine_tracks(ss)
    ts = ss.dae.ts
    return wall, bus, names, ts.t, ts.x[:, om], ts.x[:, de]


def run_wadc(system, bus_id: int, t_end: float, step: float):
    from wadc.sim.events import BusFault
    from wadc.sim.simulator import Simulator
    sim = Simulator(system, step=step)
    sim.add(BusFault(bus_id, 1.0, 1.1, 0.0, 1e-4))
    t0 = time.perf_counter()
    sim.advance(t_end)
    wall = time.perf_counter() - t0
    return wall, sim


def one_case(andes, name: str, path: str, args) -> dict:
    from wadc.case.loader import case_from_dict
    from wadc.errors import CaseError
    from wadc.io.andes_import import import_andes
    from wadc.sim.system import build_system

    out: dict = {"case": name, "andes_case": path}
    t0 = time.perf_counter()
    try:
        raw = import_andes(andes.get_case(path))
    except CaseError as exc:
        out["unsupported"] = exc.problems if hasattr(exc, "problems") else str(exc)
        return out
    out["import_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    system = build_system(case_from_dict(raw, name))
    out["wadc_build_s"] = time.perf_counter() - t0
    out.update(buses=system.nb, states=system.nx, unknowns=system.n, sparse=system.sparse)

    a_walls = []
    for _ in range(args.repeats):
        wall, bus, names, ta, oma, dea = run_andes(andes, name, path, args.t_end, args.andes_step)
        a_walls.append(wall)
    bus_id = int(bus) if float(bus).is_integer() else bus
    run_wadc(system, bus_id, min(args.t_end, 1.2), args.step)        # warm-up (numba cache load)
    w_walls = []
    for _ in range(args.repeats):
        wall, sim = run_wadc(system, bus_id, args.t_end, args.step)
        w_walls.append(wall)
    res = sim.results()
    om = np.column_stack([np.interp(ta, res.t, res[f"{g}.omega"]) for g in names])
    de = np.column_stack([np.interp(ta, res.t, res[f"{g}.delta"]) for g in names])
    peak = float(np.abs(oma - 1.0).max())
    rel_w = (de - de[:, :1]) - (dea - dea[:, :1])
    med = statistics.median
    out.update({
        "fault_bus": bus_id, "t_end_s": args.t_end, "repeats": args.repeats,
        "andes_step_s": args.andes_step or 1 / 30, "wadc_step_s": args.step,
        "andes_s": med(a_walls), "wadc_s": med(w_walls), "speedup": med(a_walls) / med(w_walls),
        "wadc_ms_per_step": med(w_walls) / max(sim.stats["steps"], 1) * 1e3,
        "wadc_steps": sim.stats["steps"], "wadc_jacobians": sim.stats["jacobians"],
        "speed_diff_rel_peak": float(np.abs(om - oma).max() / peak) if peak > 0 else 0.0,
        "angle_diff_deg": float(np.degrees(np.abs(rel_w).max())),
    })
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="one JSON object per case, one per line")
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--t-end", type=float, default=10.0)
    ap.add_argument("--step", type=float, default=0.005, help="wadc step, s")
    ap.add_argument("--andes-step", type=float, default=None, help="ANDES step, s (default: ANDES's 1/30)")
    args = ap.parse_args()
    import andes
    andes.config_logger(stream_level=40)
    for name in args.cases:
        r = one_case(andes, name, CASES[name], args)
        if args.json:
            print(json.dumps(r), flush=True)
        else:
            print(r, flush=True)


if __name__ == "__main__":
    main()
