"""wadc's small-signal modes against ANDES's eigenvalue analysis (EIG) on ANDES's own cases, in one run.

    python benchmarks/eig_vs_andes.py --json                       # npcc, EI_33, GBnetwork
    python benchmarks/eig_vs_andes.py --cases npcc --search        # wadc's sparse mode search as well

Issue 10's target: the electromechanical modes within 1 % in frequency and 0.005 in damping ratio.
Both engines linearise at the same operating point: every case is imported with ``andes_q_split`` (as
benchmarks/scale.py; EI_33 runs with scale.py's documented modification, in both engines alike).

Modes compared: the band 0.1-2.5 Hz with damping ratio below --zeta-max (0.3), and electromechanical on
both sides by the same rule: at least 20 % of the mode's participation (|left| * |right| eigenvector
entries, normalised per mode) in rotor angles and speeds (wadc's ``electromechanical_modes``; on ANDES's
side computed from its EIG eigenvectors N and W and its state names). Matching is one to one, nearest
eigenvalue first (greedy over all pairs by distance); unmatched modes on either side are counted and
listed. Reported: the worst frequency error (% of ANDES's frequency) and the worst damping-ratio
difference over the matched pairs, the pairs themselves, and both engines' times: ANDES's EIG.run (state
matrix, eigenvalues, participation factors), wadc's dense ``linearize(...).modes()`` (all modes, with
participation) and, with --search, wadc's sparse ``search_modes`` (shift-and-invert Arnoldi of the band).
Builds and power flows are timed apart.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scale import CASES as _ALL, VARIANTS  # noqa: E402

CASES = {k: _ALL[k] for k in ("kundur_full", "ieee39", "npcc", "EI_33", "GBnetwork")}
FMIN, FMAX, MECH = 0.1, 2.5, 0.2


def andes_modes(andes, path: str, zeta_max: float):
    """ANDES's eigenvalues in the band that are electromechanical by the same participation rule, with
    its times (load+power flow, EIG)."""
    t0 = time.perf_counter()
    ss = andes.load(path, setup=True, no_output=True, default_config=True)
    ss.PFlow.run()
    t_pf = time.perf_counter() - t0
    t0 = time.perf_counter()
    ss.EIG.run()
    t_eig = time.perf_counter() - t0
    mu = np.asarray(ss.EIG.mu, dtype=complex)
    p = np.abs(ss.EIG.W) * np.abs(ss.EIG.N)          # [state, mode]
    p = p / np.where(p.sum(axis=0) > 0, p.sum(axis=0), 1.0)
    names = [str(n) for n in ss.EIG.x_name]
    mech = np.array([n.split()[0] in ("omega", "delta") for n in names])
    out = []
    for k, s in enumerate(mu):
        f = s.imag / (2 * np.pi)
        z = -s.real / abs(s) if abs(s) > 0 else 1.0
        if s.imag > 0 and FMIN <= f <= FMAX and z < zeta_max:
            out.append((complex(s), float(p[mech, k].sum())))
    return out, {"andes_load_pflow_s": t_pf, "andes_eig_s": t_eig, "andes_states": len(mu)}


def match(ours: list[complex], theirs: list[complex]):
    """One-to-one pairs, nearest first: (i, j) indices, and the unmatched of each side."""
    d = [(abs(a - b), i, j) for i, a in enumerate(ours) for j, b in enumerate(theirs)]
    d.sort()
    used_i, used_j, pairs = set(), set(), []
    for _, i, j in d:
        if i not in used_i and j not in used_j:
            pairs.append((i, j))
            used_i.add(i)
            used_j.add(j)
    return pairs, [i for i in range(len(ours)) if i not in used_i], [j for j in range(len(theirs)) if j not in used_j]


def _zeta(s: complex) -> float:
    return -s.real / abs(s)


def compare(ours: list[complex], theirs: list[complex]) -> dict:
    pairs, un_w, un_a = match(ours, theirs)
    rows = []
    for i, j in pairs:
        a, b = ours[i], theirs[j]
        rows.append({"wadc": [a.real, a.imag], "andes": [b.real, b.imag],
                     "f_hz": b.imag / (2 * np.pi),
                     "f_err_pct": 100 * abs(a.imag - b.imag) / abs(b.imag),
                     "zeta_wadc": _zeta(a), "zeta_andes": _zeta(b), "zeta_diff": abs(_zeta(a) - _zeta(b))})
    rows.sort(key=lambda r: r["f_hz"])
    return {"matched": len(pairs), "unmatched_wadc": [[ours[i].real, ours[i].imag] for i in un_w],
            "unmatched_andes": [[theirs[j].real, theirs[j].imag] for j in un_a],
            "worst_f_err_pct": max((r["f_err_pct"] for r in rows), default=None),
            "worst_zeta_diff": max((r["zeta_diff"] for r in rows), default=None),
            "within_target": bool(rows) and not un_w and not un_a
            and max(r["f_err_pct"] for r in rows) < 1.0 and max(r["zeta_diff"] for r in rows) < 0.005,
            "pairs": rows}


def one_case(andes, name: str, path: str, args) -> dict:
    from wadc.analysis.linear import electromechanical_modes, linearize, search_modes
    from wadc.case.loader import case_from_dict
    from wadc.io.andes_import import import_andes
    from wadc.sim.system import build_system

    out: dict = {"case": name, "andes_case": path, "band_hz": [FMIN, FMAX], "zeta_max": args.zeta_max,
                 "electromechanical_rule": f"rotor angle+speed participation >= {MECH}"}
    if name in VARIANTS:
        from wadc.io.andes_runs import andes_variant
        edit, why = VARIANTS[name]
        path = andes_variant(path, edit, Path(tempfile.mkdtemp(prefix="wadc-eig-")) / Path(path).name)
        out["modified"] = why
    else:
        path = andes.get_case(path)
    t0 = time.perf_counter()
    system = build_system(case_from_dict(import_andes(path, andes_q_split=True), name))
    out.update(wadc_build_s=time.perf_counter() - t0, buses=system.nb, states=system.nx)

    theirs, times = andes_modes(andes, path, args.zeta_max)
    out.update(times)
    a_em = [s for s, pm in theirs if pm >= MECH]
    out["andes_in_band"] = len(theirs)
    out["andes_electromechanical"] = len(a_em)

    t0 = time.perf_counter()
    modes = linearize(system).modes()
    out["wadc_dense_s"] = time.perf_counter() - t0
    em = [m for m in electromechanical_modes(modes, fmin=FMIN, fmax=FMAX, threshold=MECH)
          if m.damping_ratio < args.zeta_max]
    out["wadc_in_band"] = sum(1 for m in modes if FMIN <= m.frequency_hz <= FMAX and m.damping_ratio < args.zeta_max)
    out["wadc_electromechanical"] = len(em)
    out["dense"] = compare([m.eigenvalue for m in em], a_em)
    # every in-band eigenvalue of both engines, electromechanical or not: a mode one side classes as
    # electromechanical and the other does not shows here as a match
    allw = [m.eigenvalue for m in modes if FMIN <= m.frequency_hz <= FMAX and m.damping_ratio < args.zeta_max]
    c = compare(allw, [s for s, _ in theirs])
    out["all_in_band"] = {k: c[k] for k in ("matched", "worst_f_err_pct", "worst_zeta_diff")}
    out["all_in_band"].update(unmatched_wadc=len(c["unmatched_wadc"]), unmatched_andes=len(c["unmatched_andes"]))
    if args.search:
        t0 = time.perf_counter()
        found = search_modes(system, fmin=FMIN, fmax=FMAX, zeta_max=args.zeta_max)
        out["wadc_search_s"] = time.perf_counter() - t0
        sem = electromechanical_modes(found, fmin=FMIN, fmax=FMAX, threshold=MECH)
        out["search"] = {k: v for k, v in compare([m.eigenvalue for m in sem], a_em).items() if k != "pairs"}
        out["search"]["found"] = len(sem)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="one JSON object per case, one per line")
    ap.add_argument("--cases", nargs="*", default=["npcc", "EI_33", "GBnetwork"], choices=list(CASES))
    ap.add_argument("--zeta-max", type=float, default=0.3, help="damping-ratio bound of the modes compared")
    ap.add_argument("--search", action="store_true", help="also time wadc's sparse search_modes")
    args = ap.parse_args()
    import andes
    andes.config_logger(stream_level=40)
    for name in args.cases:
        r = one_case(andes, name, CASES[name], args)
        if args.json:
            print(json.dumps(r), flush=True)
        else:
            d = r["dense"]
            print(f"{name}: {r['buses']} buses, {r['states']} states; EM modes wadc {r['wadc_electromechanical']}"
                  f" ANDES {r['andes_electromechanical']}, matched {d['matched']}, unmatched wadc "
                  f"{len(d['unmatched_wadc'])} ANDES {len(d['unmatched_andes'])}; worst f {d['worst_f_err_pct']}"
                  f" %, worst zeta {d['worst_zeta_diff']}; ANDES EIG {r['andes_eig_s']:.2f} s, wadc dense "
                  f"{r['wadc_dense_s']:.2f} s" + (f", search {r['wadc_search_s']:.2f} s" if args.search else ""),
                  flush=True)


if __name__ == "__main__":
    main()
