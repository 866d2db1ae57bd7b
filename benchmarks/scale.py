"""wadc against ANDES from Kundur to the 2,224-bus GB network, in the same run.

    python benchmarks/scale.py --json                 # all cases
    python benchmarks/scale.py --cases ieee39 npcc    # some

Per case (ANDES's own case files, imported through wadc's importer): a three-phase fault (xf = 1e-4 pu)
at the most connected bus without a generator from 1.0 to 1.1 s, the case's own events disabled, T s
simulated (10 s; --t-end). Reported: buses, states, wadc build time (import excluded, reported apart),
wall and CPU (process) times of both engines (medians of --repeats; ANDES at its default step 1/30 s, wadc
at 5 ms), their ratios, ms per step, and trajectory errors: max |omega - omega_ref| over all machines
divided by the peak speed deviation, and the max rotor-angle difference (degrees, angles relative to the
first machine), of wadc against ANDES at 1/30 s (``speed_diff_rel_peak``, ``angle_diff_deg``) and of both
engines against an ANDES reference at --ref-step (1/120 s; ``wadc_vs_ref_*``, ``andes_vs_ref_*``). wadc
runs once more at ANDES's own step (``at_andes_step``: the same trapezoidal rule at the same step, so the
cost of both engines for the same step error; --no-matched skips it), and with the opt-in adaptive step
from 5 ms up to --max-step (``adaptive``: results at its own step ends). The ANDES runs and the measures are
wadc.io.andes_runs, which the side-by-side tests use too. Cases in VARIANTS run modified in both engines
alike (the modification and why: ``modified``). Every case is imported with ``andes_q_split``: where
several generators hold one bus (GB's bus 408, npcc's 23 and 54, EI_33's 101023 and 101054) the power
flow leaves their reactive split undetermined, and each keeps its share from ANDES's own power flow, so
that both engines start from the same operating point.

A case the importer cannot read is reported with the importer's list of what it cannot map.
"""

from __future__ import annotations

import argparse
import json
import os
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


def _ei33_fix(sheets) -> None:
    g = sheets["IEEEG1"]
    g.loc[g["idx"] == "IEEEG1_9", "K6"] = 0.0
    sheets.pop("Toggler", None)
    sheets.pop("Toggle", None)


#: cases run modified in both engines alike, with why: (edit of the xlsx sheets, description)
VARIANTS = {
    "EI_33": (_ei33_fix, "IEEEG1_9's K6 = 0.42 set to 0: it has no second machine (syn2) to drive, so ANDES, "
                         "which normalises the eight fractions by their sum, starts its output at 1/1.42 of the "
                         "machine's power and its own initialisation fails; K1 + K3 + K5 = 1 already, so the "
                         "high-pressure fractions are unchanged. Its load-shedding Toggle dropped (every case's "
                         "own events are disabled here)"),
}


#: fault buses fixed where the default would be a different study: kundur_full bus 8, as vs_andes.py;
#: GBnetwork bus 500 (a fault at the default bus 474 separates the GENCLS machines: ANDES stops at 2.3 s)
FAULT_BUS = {"kundur_full": 8, "GBnetwork": 500}


#: what each engine's time covers (in the JSON of every case)
TIMES_COVER = {
    "andes": "System.TDS.run() alone, after loading, setup and the power flow: its dynamic initialisation "
             "(TDS.init, 1.6-2.7 % of the run on npcc and kundur_full), integration at its step, events and its "
             "storage of every step (ANDES's default outputs off: no_output)",
    "wadc": "Simulator.advance(t_end) alone, after build_system and Simulator(...) (initial point) and add(fault): "
            "integration, events (network re-solved), recording of every step (all states and signals) into "
            "memory no earlier run has used (each repeat's Simulator is kept, as ANDES's runs are, so a repeat "
            "cannot reuse a freed record: a run in a new process cannot either), its pages faulted in within the "
            "run (one madvise call per buffer for the rows each integrator call writes), and the non-finite "
            "(each row as it is written) and loss-of-synchronism checks; not Simulator.results() (a copy of the "
            "record)",
}


def run_wadc(system, bus_id: int, t_end: float, step: float, max_step: float | None = None):
    from wadc.sim.events import BusFault
    from wadc.sim.simulator import Simulator
    sim = Simulator(system, step=step, max_step=max_step)
    sim.add(BusFault(bus_id, 1.0, 1.1, 0.0, 1e-4))
    w0, c0 = time.perf_counter(), time.process_time()
    sim.advance(t_end)
    return time.perf_counter() - w0, time.process_time() - c0, sim


def one_case(andes, name: str, path: str, args) -> dict:
    from wadc.case.loader import case_from_dict
    from wadc.io.andes_runs import andes_error, fault_run, wadc_error
    from wadc.errors import CaseError
    from wadc.io.andes_import import import_andes
    from wadc.sim.system import build_system

    out: dict = {"case": name, "andes_case": path, "load_avg_start": os.getloadavg()[0]}
    if name in VARIANTS:
        import tempfile
        from pathlib import Path

        from wadc.io.andes_runs import andes_variant
        edit, why = VARIANTS[name]
        path = andes_variant(path, edit, Path(tempfile.mkdtemp(prefix="wadc-scale-")) / Path(path).name)
        out["modified"] = why
    src = path if name in VARIANTS else andes.get_case(path)
    t0 = time.perf_counter()
    skipped: tuple[str, ...] = ()
    try:
        raw = import_andes(src, andes_q_split=True)
    except CaseError as exc:
        out["unsupported"] = exc.problems if hasattr(exc, "problems") else str(exc)
        if not args.skip_unsupported:
            return out
        # both engines without those devices: wadc's importer leaves them out, ANDES takes them out of service
        from wadc.io.andes_import import _unsupported, load_andes_system
        skipped = tuple(m for m, _, _ in _unsupported(load_andes_system(src))[0])
        raw = import_andes(src, skip_unsupported=True, andes_q_split=True)
        out["out_of_service_in_both"] = list(skipped)
    out["import_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        system = build_system(case_from_dict(raw, name))
    except CaseError as exc:
        out["not_buildable"] = exc.problems if hasattr(exc, "problems") else str(exc)
        return out
    out["wadc_build_s"] = time.perf_counter() - t0
    out.update(buses=system.nb, states=system.nx, unknowns=system.n, sparse=system.sparse)

    med = statistics.median
    runs = [fault_run(path, FAULT_BUS.get(name), args.t_end, args.andes_step, out_of_service=skipped)
            for _ in range(args.repeats)]
    bus = runs[0].bus
    bus_id = int(bus) if float(bus).is_integer() else bus
    run_wadc(system, bus_id, min(args.t_end, 1.2), args.step)        # warm-up (numba cache load)
    # every repeat's Simulator (and its record) kept, as ANDES's systems are in ``runs`` (TIMES_COVER)
    w = [run_wadc(system, bus_id, args.t_end, args.step) for _ in range(args.repeats)]
    sim = w[-1][2]
    res = sim.results()
    a_wall, a_cpu = med(r.wall_s for r in runs), med(r.cpu_s for r in runs)
    w_wall, w_cpu = med(x[0] for x in w), med(x[1] for x in w)
    speed, angle = wadc_error(runs[0], res)
    out.update({
        "fault_bus": bus_id, "t_end_s": args.t_end, "repeats": args.repeats,
        "andes_step_s": runs[0].step, "wadc_step_s": args.step,
        "andes_s": a_wall, "wadc_s": w_wall, "speedup": a_wall / w_wall,
        "andes_cpu_s": a_cpu, "wadc_cpu_s": w_cpu, "speedup_cpu": a_cpu / w_cpu,
        "wadc_ms_per_step": w_wall / max(sim.stats["steps"], 1) * 1e3,
        "wadc_steps": sim.stats["steps"], "wadc_jacobians": sim.stats["jacobians"],
        "wadc_iterations": sim.stats["iterations"],
        "wadc_record_mb": (res.Z.nbytes + res.W.nbytes + res.t.nbytes) / 1e6,
        "times_cover": TIMES_COVER,
        "speed_diff_rel_peak": speed, "angle_diff_deg": angle,
    })
    matched = None
    if args.matched:
        # wadc at ANDES's own step: the same trapezoidal rule at the same step, so the same step error
        # (checked against the reference below); the cost of the two engines for equal accuracy
        m = [run_wadc(system, bus_id, args.t_end, runs[0].step) for _ in range(args.repeats)]
        msim = m[-1][2]
        matched = msim.results()
        m_wall, m_cpu = med(x[0] for x in m), med(x[1] for x in m)
        ms, ma = wadc_error(runs[0], matched)
        out["at_andes_step"] = {
            "wadc_step_s": runs[0].step, "wadc_s": m_wall, "wadc_cpu_s": m_cpu, "speedup": a_wall / m_wall,
            "speedup_cpu": a_cpu / m_cpu, "wadc_steps": msim.stats["steps"],
            "wadc_jacobians": msim.stats["jacobians"], "wadc_iterations": msim.stats["iterations"],
            "speed_diff_rel_peak": ms, "angle_diff_deg": ma}
    adaptive = None
    if args.max_step > 0:
        # the opt-in adaptive step from the default 5 ms up to --max-step (local error controlled), results
        # at its own step ends: fair where its error against the reference is no larger than ANDES's
        a = [run_wadc(system, bus_id, args.t_end, args.step, args.max_step) for _ in range(args.repeats)]
        asim = a[-1][2]
        adaptive = asim.results()
        d_wall, d_cpu = med(x[0] for x in a), med(x[1] for x in a)
        ds, da = wadc_error(runs[0], adaptive)
        out["adaptive"] = {
            "wadc_step_s": args.step, "max_step_s": args.max_step, "wadc_s": d_wall, "wadc_cpu_s": d_cpu,
            "speedup": a_wall / d_wall, "speedup_cpu": a_cpu / d_cpu, "wadc_steps": asim.stats["steps"],
            "wadc_jacobians": asim.stats["jacobians"], "wadc_iterations": asim.stats["iterations"],
            "rejected_steps": asim.stats["rejected_steps"], "speed_diff_rel_peak": ds, "angle_diff_deg": da}
    if args.ref_step > 0:
        # both engines against a fine ANDES run: the step error of each, not their difference
        ref = fault_run(path, bus, args.t_end, args.ref_step, out_of_service=skipped)
        ws, wa = wadc_error(ref, res)
        as_, aa = andes_error(ref, runs[0])
        out.update({"ref_step_s": ref.step, "wadc_vs_ref_speed": ws, "wadc_vs_ref_angle_deg": wa,
                    "andes_vs_ref_speed": as_, "andes_vs_ref_angle_deg": aa})
        if matched is not None:
            ms, ma = wadc_error(ref, matched)
            out["at_andes_step"].update({"wadc_vs_ref_speed": ms, "wadc_vs_ref_angle_deg": ma})
        if adaptive is not None:
            ds, da = wadc_error(ref, adaptive)
            out["adaptive"].update({"wadc_vs_ref_speed": ds, "wadc_vs_ref_angle_deg": da})
    out["load_avg_end"] = os.getloadavg()[0]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="one JSON object per case, one per line")
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--t-end", type=float, default=10.0)
    ap.add_argument("--step", type=float, default=0.005, help="wadc step, s")
    ap.add_argument("--andes-step", type=float, default=None, help="ANDES step, s (default: ANDES's 1/30)")
    ap.add_argument("--plot", default=None, help="write the cost-per-step figure (PNG) here")
    ap.add_argument("--from-json", default=None,
                    help="plot the rows of an earlier --json run (a file of JSON lines) instead of running")
    ap.add_argument("--skip-unsupported", action="store_true",
                    help="run a case with models wadc cannot map without them, in both engines")
    ap.add_argument("--no-matched", dest="matched", action="store_false",
                    help="skip wadc's runs at ANDES's own step (reported under 'at_andes_step')")
    ap.add_argument("--max-step", type=float, default=0.08,
                    help="largest step of wadc's opt-in adaptive run, s (reported under 'adaptive'; 0: none)")
    ap.add_argument("--ref-step", type=float, default=1 / 120,
                    help="step of the ANDES reference both engines are measured against, s (0: none)")
    args = ap.parse_args()
    if args.from_json:
        with open(args.from_json) as fh:
            plot([json.loads(line) for line in fh if line.strip()], args.plot or "scale.png")
        return
    import andes
    andes.config_logger(stream_level=40)
    rows = []
    for name in args.cases:
        r = one_case(andes, name, CASES[name], args)
        rows.append(r)
        if args.json:
            print(json.dumps(r), flush=True)
        else:
            print(r, flush=True)
    if args.plot:
        plot(rows, args.plot)


def plot(rows: list[dict], path: str) -> None:
    """Cost per step against the number of buses, both engines (log-log), with a line of slope one."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = [r for r in rows if "wadc_s" in r]
    nb = np.array([r["buses"] for r in rows], dtype=float)
    w = np.array([r["wadc_cpu_s"] / r["wadc_steps"] * 1e3 for r in rows])
    a = np.array([r["andes_cpu_s"] / (r["t_end_s"] / r["andes_step_s"]) * 1e3 for r in rows])
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.loglog(nb, w, "o-", label=f"wadc, {rows[0]['wadc_step_s'] * 1e3:g} ms step")
    ax.loglog(nb, a, "s-", label="ANDES 2.0, 1/30 s step")
    ax.loglog(nb, w[0] * nb / nb[0], "k:", lw=0.8, label="proportional to buses")
    for r, x, y in zip(rows, nb, w):
        ax.annotate(r["case"], (x, y), textcoords="offset points", xytext=(4, -10), fontsize=7)
    ax.set_xlabel("buses")
    ax.set_ylabel("CPU time per step, ms")
    ax.set_title("Cost per step, 10 s with a bus fault")
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
