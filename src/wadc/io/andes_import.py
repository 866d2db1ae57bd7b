"""Import any case ANDES reads (its xlsx/json, PSS/E raw+dyr) through ANDES's own parser.

ANDES (GPL-3.0) is an optional extra: ``pip install wadc[andes]``. The supported ANDES models map as

    Bus, Line (transformers where Vn1 != Vn2, tap != 1 or phi != 0), PQ (with ANDES's TDS conversion
    shares p2p/p2i/p2z, q2q/q2i/q2z), Shunt, PV, Slack, GENROU, GENCLS, EXDC2, IEEEX1, EXST1, IEEET1, ESDC2A, EXAC1,
    ESST3A, EXAC4, ESST4B, IEEEST, ST2CUT (inputs 1 speed, 3 power, 5 voltage; local bus), TGOV1, TGOV1N, IEEEG1 (with its second machine syn2), IEESGO; Toggle (of a Line) and Fault become the scenario ``andes-events``; BusFreq and ACEc
    (measurements nothing in the case acts on) are skipped.

Any other model present in the case is refused in one message listing every such model (how many
devices, and what leaving it out means); ``skip_unsupported=True`` (``wadc import-andes
--skip-unsupported``) imports the case without them and names them in the case description. Metadata
sheets (``Summary``) are not devices and are ignored. Every in-service flag ``u`` is honoured: an
out-of-service load, shunt, machine (with its controllers), exciter, governor or stabiliser is left
out (ANDES then holds the machine's field voltage / mechanical power at their initial values, as the
case without that controller does in wadc), and a disabled Toggle or Fault is not an event. What was
left out is named in the case description. Machine and control parameters are taken as entered
(machine base); network values in per unit on the system base. Where ANDES 2.0 integrates a model
otherwise than its equations say, the import reproduces what ANDES integrates and says so in the
description: ESDC2A's TR (taken as 0) and IEEEX1's regulator limits (constant, ``VT_LIMITS = 0``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from wadc.errors import CaseError, WadcError
from wadc.models.pss import ST2CUT_MODES

SUPPORTED = {"Bus", "Line", "PQ", "Shunt", "PV", "Slack", "GENROU", "GENCLS", "EXDC2", "IEEEX1", "EXST1", "IEEET1",
             "ESDC2A", "EXAC1", "ESST3A", "EXAC4", "ESST4B", "IEEEST", "ST2CUT", "TGOV1", "IEEEG1", "IEESGO", "TGOV1N", "Toggle", "Fault", "Area", "Zone"}
EXCITERS = ("EXDC2", "IEEEX1", "EXST1", "IEEET1", "ESDC2A", "EXAC1", "ESST3A", "EXAC4", "ESST4B")
EXCITER_PARAMS = {
    "EXDC2": ("TR", "TA", "TC", "TB", "TE", "TF1", "KF1", "KA", "KE", "VRMAX", "VRMIN", "E1", "SE1", "E2", "SE2"),
    "EXST1": ("TR", "VIMAX", "VIMIN", "TC", "TB", "KA", "TA", "VRMAX", "VRMIN", "KC", "KF", "TF"),
    # their 'Switch' is unused by PSS/E and ANDES alike
    "IEEET1": ("TR", "KA", "TA", "VRMAX", "VRMIN", "KE", "TE", "KF", "TF", "E1", "SE1", "E2", "SE2"),
    "ESDC2A": ("TR", "KA", "TA", "TB", "TC", "VRMAX", "VRMIN", "KE", "TE", "KF", "TF1", "E1", "SE1", "E2", "SE2"),
    "EXAC1": ("TR", "TB", "TC", "KA", "TA", "VRMAX", "VRMIN", "TE", "KF", "TF", "KC", "KD", "KE", "E1", "SE1", "E2",
              "SE2"),
    "ESST3A": ("TR", "VIMAX", "VIMIN", "KM", "TC", "TB", "KA", "TA", "VRMAX", "VRMIN", "KG", "KP", "KI", "VBMAX",
               "KC", "XL", "VGMAX", "THETAP", "TM", "VMMAX", "VMMIN"),
    "EXAC4": ("TR", "VIMAX", "VIMIN", "TC", "TB", "KA", "TA", "VRMAX", "VRMIN", "KC"),
    "ESST4B": ("TR", "KPR", "KIR", "VRMAX", "VRMIN", "TA", "KPM", "KIM", "VMMAX", "VMMIN", "KG", "KP", "KI", "VBMAX",
               "KC", "XL", "THETAP", "VGMAX"),
}
EXCITER_PARAMS["IEEEX1"] = EXCITER_PARAMS["EXDC2"]
PSS_PARAMS = {
    "IEEEST": ("MODE", "A1", "A2", "A3", "A4", "A5", "A6", "T1", "T2", "T3", "T4", "T5", "T6", "KS", "LSMAX", "LSMIN",
               "VCU", "VCL"),
    "ST2CUT": ("MODE", "MODE2", "K1", "K2", "T1", "T2", "T3", "T4", "T5", "T6", "T7", "T8", "T9", "T10", "LSMAX",
               "LSMIN", "VCU", "VCL"),
}
GOVERNORS = ("TGOV1", "TGOV1N", "IEEEG1", "IEESGO")
GOVERNOR_PARAMS = {
    "TGOV1": ("R", "T1", "VMAX", "VMIN", "T2", "T3", "Dt"),
    "IEEEG1": ("K", "T1", "T2", "T3", "UO", "UC", "PMAX", "PMIN", "T4", "K1", "K2", "T5", "K3", "K4", "T6", "K5",
               "K6", "T7", "K7", "K8"),
    "IEESGO": ("T1", "T2", "T3", "T4", "T5", "T6", "K1", "K2", "K3", "PMAX", "PMIN"),
}
GOVERNOR_PARAMS["TGOV1N"] = GOVERNOR_PARAMS["TGOV1"]
# IEEEG1: K, PMAX and PMIN are on its turbine base Tn (0: the machine's), wadc's on the machine base;
# ANDES does not convert the valve rate limits UO and UC (not 'power' parameters there), so that in its
# system-base equations they act on the system base: carried over as such, to reproduce ANDES.
IEEEG1_POWER = ("K", "PMAX", "PMIN")
IEEEG1_SYSTEM_BASE = ("UO", "UC")
# measurement devices without effect on the dynamics unless a supported model reads them (none does)
PASSIVE = {"BusFreq", "ACEc"}
# sheets that describe the case rather than hold devices
METADATA = {"Summary"}
# what leaving out a device of an unsupported model means, by its ANDES group
_SKIP_MEANS = {
    "Exciter": "its machine would keep a constant field voltage",
    "TurbineGov": "its machine would keep a constant mechanical power",
    "PSS": "its exciter would run without the stabiliser signal",
}


def _andes():
    try:
        import andes  # noqa: F401
    except ImportError:
        raise WadcError("the ANDES importer needs ANDES: pip install 'wadc[andes]'") from None
    import andes
    andes.config_logger(stream_level=40)
    return andes


def load_andes_system(path: str | Path, dyr: str | Path | None = None):
    andes = _andes()
    path = str(path)
    if not Path(path).exists():
        raise CaseError(path, ["file not found"])
    kwargs: dict[str, Any] = {"no_output": True, "default_config": True}
    if dyr is not None:
        kwargs["addfile"] = str(dyr)
    try:
        ss = andes.load(path, setup=True, **kwargs)
    except Exception as exc:        # ANDES's parsers raise what their readers raise (zip, json, xlsx, raw)
        raise CaseError(path, [f"ANDES could not read this file ({type(exc).__name__}: {exc})"]) from None
    if ss is None:
        raise CaseError(path, ["ANDES could not parse this file"])
    return ss


def _rows(model, vin: bool = True) -> list[dict[str, Any]]:
    if model.n == 0:
        return []
    return model.as_df(vin=vin).to_dict(orient="records")


def _num(v, default=0.0) -> float:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return default
    return float(v)


def _on(row) -> bool:
    return _num(row.get("u"), 1.0) != 0.0


def _unsupported(ss) -> tuple[list[tuple[str, int, str]], set]:
    """(model, in-service count, why) of every ANDES model in service in the case that the importer
    cannot map, and the idx of all their devices (so that controllers attached to them are known)."""
    out, ids = [], set()
    for name, model in ss.models.items():
        if model.n > 0 and name not in SUPPORTED | PASSIVE | METADATA:
            ids |= set(model.idx.v)
            u = getattr(model, "u", None)
            n_on = model.n if u is None else sum(1 for x in u.v if _num(x, 1.0) != 0.0)
            if n_on:
                group = getattr(model, "group", "")
                why = _SKIP_MEANS.get(group, f"no wadc model of the ANDES group {group or '(none)'}")
                out.append((name, n_on, why))
    return out, ids


def import_andes(path: str | Path, dyr: str | Path | None = None,
                 skip_unsupported: bool = False, andes_q_split: bool = False) -> dict[str, Any]:
    """Return a wadc case (plain data, validated) built from an ANDES-readable case.

    With ``skip_unsupported`` the devices of models the importer cannot map are left out (and named in
    the case description) instead of refusing the case. With ``andes_q_split`` ANDES's own power flow is
    run and, where several generators hold one bus's voltage, each keeps its reactive output from it
    (``q_split_mvar``): the power flow fixes only their sum, wadc splits it by rating, ANDES's Newton
    step as it happens to fall (GB's bus 408: equally between machines of 100 and 1,400 MVA). The same
    operating point as ANDES, for side-by-side comparisons of the dynamics."""
    ss = load_andes_system(path, dyr)
    source = str(path)
    problems = []
    unsupported, skipped_idx = _unsupported(ss)
    if unsupported and not skip_unsupported:
        problems = [f"ANDES model {name} ({n} device{'s' if n > 1 else ''}) is not supported by the importer"
                    f" (left out, {why})" for name, n, why in unsupported]
        problems.append("to import the case without them, pass --skip-unsupported "
                        "(import_andes(..., skip_unsupported=True))")
        raise CaseError(source, problems)
    left_out = [f"{name} x{n} (unsupported: {why})" for name, n, why in unsupported]
    off_idx: set = set()      # devices out of service in the source; their controllers go with them

    sbase = float(ss.config.mva)
    freq = float(ss.config.freq)
    # ANDES bus idx may be strings; wadc needs integers
    bus_rows = _rows(ss.Bus)
    ids: dict[Any, int] = {}
    for k, b in enumerate(bus_rows):
        idx = b["idx"]
        ids[idx] = int(idx) if isinstance(idx, (int, float)) and float(idx).is_integer() else k + 1
    if len(set(ids.values())) != len(ids):
        ids = {b["idx"]: k + 1 for k, b in enumerate(bus_rows)}

    raw: dict[str, Any] = {
        "system": {"name": Path(source).stem, "base_mva": sbase, "frequency_hz": freq,
                   "description": f"imported from {Path(source).name} through ANDES {__import__('andes').__version__}"},
        "bus": [], "line": [], "transformer": [], "shunt": [], "load": [], "generator": [], "scenarios": {},
    }
    for b in bus_rows:
        if _num(b["u"], 1.0) != 1.0:
            problems.append(f"Bus {b['idx']}: out-of-service buses are not supported")
        raw["bus"].append({"id": ids[b["idx"]], "name": str(b["name"]), "base_kv": _num(b["Vn"]),
                           "v0": _num(b["v0"], 1.0), "angle0_deg": math.degrees(_num(b["a0"])),
                           **({"area": int(b["area"])} if b.get("area") not in (None, "None") and
                              str(b.get("area")).isdigit() else {})})

    # network values on the system base: use the converted values (vin=False)
    for ln_in, ln in zip(_rows(ss.Line), _rows(ss.Line, vin=False)):
        label = f"Line {ln['idx']}"
        for extra in ("g", "b1", "g1", "b2", "g2"):
            if abs(_num(ln[extra])) > 0:
                problems.append(f"{label}, field '{extra}': per-end shunts and conductance are not supported")
        is_xf = (ln_in["Vn1"] != ln_in["Vn2"]) or abs(_num(ln["tap"], 1.0) - 1.0) > 1e-12 \
            or abs(_num(ln["phi"])) > 1e-12 or _num(ln_in.get("trans")) == 1.0
        common = {"id": str(ln["idx"]), "from": ids[ln["bus1"]], "to": ids[ln["bus2"]], "r": _num(ln["r"]),
                  "x": _num(ln["x"]), "in_service": _num(ln["u"], 1.0) == 1.0}
        if is_xf:
            raw["transformer"].append({**common, "b": _num(ln["b"]), "ratio": _num(ln["tap"], 1.0),
                                       "phase_deg": math.degrees(_num(ln["phi"]))})
        else:
            raw["line"].append({**common, "b": _num(ln["b"])})

    for sh in _rows(ss.Shunt, vin=False):
        if not _on(sh):
            left_out.append(f"Shunt {sh['idx']} (out of service)")
            continue
        raw["shunt"].append({"id": str(sh["idx"]), "bus": ids[sh["bus"]], "g_mw": _num(sh["g"]) * sbase,
                             "b_mvar": _num(sh["b"]) * sbase})

    cfg = ss.PQ.config
    if int(cfg.pq2z) == 1:
        pzip = {"z": float(cfg.p2z), "i": float(cfg.p2i), "p": float(cfg.p2p)}
        qzip = {"z": float(cfg.q2z), "i": float(cfg.q2i), "p": float(cfg.q2q)}
    else:
        pzip = {"z": 0.0, "i": 0.0, "p": 1.0}
        qzip = {"z": 0.0, "i": 0.0, "p": 1.0}
    for ld in _rows(ss.PQ, vin=False):
        if not _on(ld):
            left_out.append(f"PQ {ld['idx']} (out of service)")
            continue
        raw["load"].append({"id": str(ld["idx"]), "bus": ids[ld["bus"]], "p_mw": _num(ld["p0"]) * sbase,
                            "q_mvar": _num(ld["q0"]) * sbase, "p_zip": pzip, "q_zip": qzip})

    statics: dict[Any, dict[str, Any]] = {}
    for kind in ("PV", "Slack"):
        for g in _rows(getattr(ss, kind), vin=False):
            statics[g["idx"]] = {"kind": kind, **g}

    def in_service(kind: str, rows: list) -> list:
        for r in rows:
            if not _on(r):
                off_idx.add(r["idx"])
                left_out.append(f"{kind} {r['idx']} (out of service)")
        return [r for r in rows if _on(r)]

    machines = {}
    for mname in ("GENROU", "GENCLS"):
        for m in in_service(mname, _rows(getattr(ss, mname))):
            machines[m["idx"]] = (mname, m)
    for kind in ("PV", "Slack"):
        for g in _rows(getattr(ss, kind)):
            if not _on(g):
                if kind == "Slack":
                    problems.append(f"Slack {g['idx']}: an out-of-service slack generator is not supported")
                off_idx.add(g["idx"])
                statics.pop(g["idx"], None)
                left_out.append(f"{kind} {g['idx']} (out of service)")
    for midx, (mname, m) in list(machines.items()):
        if m["gen"] in off_idx:       # a machine on a static generator that is off is off too
            del machines[midx]
            off_idx.add(midx)
            left_out.append(f"{mname} {midx} (its generator {m['gen']} is out of service)")
    exciters = {e["syn"]: (name, e) for name in EXCITERS for e in in_service(name, _rows(getattr(ss, name)))}
    govs = {g["syn"]: (name, g) for name in GOVERNORS for g in in_service(name, _rows(getattr(ss, name)))}
    pss_by_avr = {p["avr"]: ("IEEEST", p) for p in in_service("IEEEST", _rows(ss.IEEEST))}
    for _, p in pss_by_avr.values():
        if _num(p["MODE"]) not in (1.0, 3.0):
            problems.append(f"IEEEST {p['idx']}, field 'MODE': input mode {p['MODE']:g} is not supported "
                            f"(1 speed, 3 power)")
    for p in in_service("ST2CUT", _rows(ss.ST2CUT)):
        if p["avr"] in pss_by_avr:
            problems.append(f"ST2CUT {p['idx']}: exciter {p['avr']} has a second stabiliser "
                            f"({pss_by_avr[p['avr']][0]} {pss_by_avr[p['avr']][1]['idx']})")
        pss_by_avr[p["avr"]] = ("ST2CUT", p)
        for mode, busr in (("MODE", "busr"), ("MODE2", "busr2")):
            m = _num(p[mode])           # ANDES reads a blank mode as 'no input'
            if m not in ST2CUT_MODES:
                problems.append(f"ST2CUT {p['idx']}, field '{mode}': input mode {m:g} is not supported "
                                f"(0 none, 1 speed, 3 electrical power, 5 bus voltage)")
            if p.get(busr) is not None and not (isinstance(p[busr], float) and math.isnan(p[busr])):
                problems.append(f"ST2CUT {p['idx']}, field '{busr}': a remote input bus is not supported")

    used_static = set()
    esdc2a_tr: list[str] = []
    # ANDES 2.0's IEEEX1 assigns VRMAX v, VRMIN v as its LagAntiWindup's bounds after the block's limiter
    # was built with VRMAX, VRMIN, which it keeps: it integrates constant limits. Reproduced while so
    ieeex1_constant = ss.IEEEX1.n > 0 and ss.IEEEX1.LA.lim.upper.name == "VRMAX"
    ieeex1_fixed: list[str] = []
    static_of: dict[str, dict] = {}     # generator id -> its ANDES static generator (PV/Slack) row
    gen_id_of = {midx: str(m["name"] if m.get("name") else midx) for midx, (_, m) in machines.items()}
    for midx, (mname, m) in machines.items():
        label = f"{mname} {midx}"
        st = statics.get(m["gen"])
        if st is None:
            problems.append(f"{label}: its static generator {m['gen']} is missing")
            continue
        if st["idx"] in used_static:
            problems.append(f"{label}: several machines on static generator {m['gen']} are not supported")
        used_static.add(st["idx"])
        if abs(_num(m.get("gammap"), 1.0) - 1.0) > 1e-12 or abs(_num(m.get("gammaq"), 1.0) - 1.0) > 1e-12:
            problems.append(f"{label}: gammap/gammaq other than 1 are not supported")
        if _num(m.get("kp")) != 0 or _num(m.get("kw")) != 0:
            problems.append(f"{label}: kp/kw feedback terms are not supported")
        machine = {"model": mname, "H": _num(m["M"]) / 2.0, "D": _num(m["D"]), "ra": _num(m["ra"]),
                   "xd1": _num(m["xd1"])}
        if mname == "GENROU":
            machine.update({k: _num(m[k]) for k in ("xl", "xd", "xq", "xq1", "xd2", "xq2", "Td10", "Tq10",
                                                    "Td20", "Tq20", "S10", "S12")})
        gen = {"id": gen_id_of[midx], "bus": ids[m["bus"]],
               "p_mw": _num(st["p0"]) * sbase, "v_set": _num(st["v0"], 1.0), "slack": st["kind"] == "Slack",
               "mva_base": _num(m["Sn"]), "machine": machine}
        if st["kind"] == "Slack":
            for b in raw["bus"]:
                if b["id"] == ids[m["bus"]]:
                    b["angle0_deg"] = math.degrees(_num(st["a0"]))
        if midx in exciters:
            ename, e = exciters.pop(midx)
            gen["exciter"] = {"model": ename, **{k: _num(e[k]) for k in EXCITER_PARAMS[ename]}}
            if ename == "ESDC2A" and gen["exciter"]["TR"] != 0:
                # ANDES 2.0's ESDC2A builds the TR sensing lag but its error signal reads the bus voltage
                # itself (esdc2a.py: vi = vref - v - WF_y): reproduced, and said in the description
                gen["exciter"]["TR"] = 0.0
                esdc2a_tr.append(str(e["idx"]))
            if ename == "IEEEX1" and ieeex1_constant:
                gen["exciter"]["VT_LIMITS"] = 0.0
                ieeex1_fixed.append(str(e["idx"]))
            if ename in ("ESST3A", "ESST4B"):
                # ANDES forms VE from the stator current on the system base; wadc's is on the machine base
                for k in ("KI", "XL"):
                    gen["exciter"][k] *= _num(m["Sn"]) / sbase
            if e["idx"] in pss_by_avr:
                pname, p = pss_by_avr.pop(e["idx"])
                gen["pss"] = {"model": pname, **{k: _num(p[k]) for k in PSS_PARAMS[pname]}}
        if midx in govs:
            gname, g = govs.pop(midx)
            if abs(_num(g.get("wref0"), 1.0) - 1.0) > 1e-12:
                problems.append(f"{gname} {g['idx']}: wref0 other than 1 is not supported")
            gen["governor"] = {"model": gname, **{k: _num(g[k]) for k in GOVERNOR_PARAMS[gname]}}
            if gname == "IEEEG1":
                sn, sn2 = _num(m["Sn"]), 0.0
                syn2 = g.get("syn2")
                if syn2 is not None and not (isinstance(syn2, float) and math.isnan(syn2)):
                    if syn2 not in machines:
                        problems.append(f"IEEEG1 {g['idx']}, field 'syn2': machine {syn2} (low-pressure output) "
                                        f"is not an in-service GENROU/GENCLS of the case")
                    else:
                        gen["governor"]["syn2"] = gen_id_of[syn2]
                        sn2 = _num(machines[syn2][1]["Sn"])
                elif any(_num(g[k]) != 0 for k in ("K2", "K4", "K6", "K8")):
                    lp = sum(_num(g[k]) for k in ("K2", "K4", "K6", "K8"))
                    hp = sum(_num(g[k]) for k in ("K1", "K3", "K5", "K7"))
                    problems.append(f"IEEEG1 {g['idx']}, fields 'K2', 'K4', 'K6', 'K8': low-pressure fractions "
                                    f"(sum {lp:g}) with no second machine (syn2): ANDES normalises by the sum of "
                                    f"all eight, so its output starts at {hp / (hp + lp):.3f} of the machine's "
                                    f"power and its own initialisation fails; move them to K1, K3, K5, K7 or "
                                    f"set them to 0")
                # turbine base: Tn, or the sum of the machines' ratings (ANDES's Sg + Sg2)
                tn = _num(g.get("Tn")) or sn + sn2
                for k in IEEEG1_POWER:
                    gen["governor"][k] *= tn / sn
                for k in IEEEG1_SYSTEM_BASE:
                    gen["governor"][k] *= sbase / sn
            if gname == "IEESGO":
                # as IEEEG1's rate limits: ANDES leaves the speed gain K1 on the system base
                tn, sn = _num(g.get("Tn")), _num(m["Sn"])
                for k in ("PMAX", "PMIN"):
                    gen["governor"][k] *= (tn if tn > 0 else sn) / sn
                gen["governor"]["K1"] *= sbase / sn
        raw["generator"].append(gen)
        static_of[gen["id"]] = st
    if andes_q_split:
        _keep_andes_q_split(ss, raw, static_of, sbase, source)
    on_skipped: dict[Any, list[str]] = {}
    for name, model in ss.models.items():
        if name not in SUPPORTED:
            for g in getattr(getattr(model, "gen", None), "v", ()):
                on_skipped.setdefault(g, []).append(name)
    for idx, st in statics.items():
        if idx not in used_static:
            why = f" (its devices of the unsupported models {', '.join(on_skipped[idx])} were left out)" \
                if idx in on_skipped else ""
            problems.append(f"{st['kind']} {idx}: static generators without a dynamic machine are not supported"
                            + why)
    for left, what in ((exciters, "exciter"), (govs, "governor"), (pss_by_avr, "PSS")):
        for key, (name, row) in left.items():
            if key in off_idx:
                left_out.append(f"{name} {row['idx']} (its device {key} is out of service)")
            elif key in skipped_idx:
                left_out.append(f"{name} {row['idx']} (its device {key} is of an unsupported model)")
            else:
                problems.append(f"{name} {row['idx']}: {what} attached to unknown device {key}")

    # ANDES numbers each model's devices on its own (pjm5bus: PQ 0 and GENROU 0); wadc's device names share
    # one namespace, so a load whose idx a machine already uses is named after its model
    gen_ids = {g["id"] for g in raw["generator"]}
    for ld in raw["load"]:
        if ld["id"] in gen_ids:
            ld["id"] = f"PQ_{ld['id']}"
    events, omitted = [], []
    toggles: dict[str, list] = {}
    for tg in _rows(ss.Toggle):
        if not _on(tg):
            # disabled in the source: not an event of the study
            left_out.append(f"Toggle {tg['idx']} (disabled)")
            continue
        if tg["model"] != "Line":
            # an event wadc cannot apply (e.g. switching a machine or motor on): dropping it silently would
            # change the study, so it is refused unless the user asks to import without it
            omitted.append(f"Toggle {tg['idx']} of {tg['model']} {tg['dev']} at t = {_num(tg['t']):g} s")
            continue
        # a Toggle flips the branch's status: trips and recloses alternate, from its status in the case
        dev = str(tg["dev"])
        line_on = next((ln["in_service"] for ln in raw["line"] + raw["transformer"] if ln["id"] == dev), True)
        toggles.setdefault(dev, [line_on, []])[1].append(_num(tg["t"]))
    for dev, (line_on, times) in toggles.items():
        times.sort()
        if not line_on:
            omitted.append(f"Toggle of {dev} closing a branch out of service in the case at t = {times[0]:g} s")
            times = times[1:]
        for k in range(0, len(times), 2):
            ev = {"type": "branch_trip", "branch": dev, "t": times[k]}
            if k + 1 < len(times):
                ev["t_reclose"] = times[k + 1]
            events.append(ev)
    for f in _rows(ss.Fault):
        if not _on(f):
            left_out.append(f"Fault {f['idx']} (disabled)")
            continue
        events.append({"type": "bus_fault", "bus": ids[f["bus"]], "t_on": _num(f["tf"]), "t_off": _num(f["tc"]),
                       "r": _num(f["rf"]), "x": max(_num(f["xf"]), 1e-8)})
    if omitted and not skip_unsupported:
        problems += [f"{what}: not representable as a wadc event" for what in omitted]
        problems.append("to import the case without these events, pass --skip-unsupported "
                        "(import_andes(..., skip_unsupported=True)); they are then named in the scenario "
                        "andes-events' description")
    if events or omitted:
        note = f" (not representable, left out: {'; '.join(omitted)})" if omitted else ""
        raw["scenarios"]["andes-events"] = {"description": "the disturbances defined in the ANDES case" + note,
                                            "t_end": 20.0, "events": events}
    if problems:
        raise CaseError(source, problems)
    if esdc2a_tr:
        raw["system"]["description"] += (f"; ESDC2A {', '.join(esdc2a_tr)}: TR taken as 0, as ANDES 2.0 simulates "
                                         f"it (its sensing lag feeds nothing)")
    if ieeex1_fixed:
        raw["system"]["description"] += (f"; IEEEX1 {', '.join(ieeex1_fixed)}: constant regulator limits "
                                         f"(VT_LIMITS = 0), as ANDES {__import__('andes').__version__} "
                                         f"integrates them (its limiter keeps VRMAX, VRMIN)")
    if left_out:
        raw["system"]["description"] += f"; left out: {'; '.join(left_out)}"

    from wadc.case.loader import case_from_dict
    case_from_dict(raw, source)   # validate now so that a bad import fails here, with its source named
    return raw


def _keep_andes_q_split(ss, raw: dict[str, Any], static_of: dict[str, dict], sbase: float, source: str) -> None:
    """``q_split_mvar`` from ANDES's power flow on every generator sharing a bus with another one."""
    per_bus: dict[int, list[dict]] = {}
    for gen in raw["generator"]:
        per_bus.setdefault(gen["bus"], []).append(gen)
    shared = [g for gl in per_bus.values() if len(gl) > 1 for g in gl]
    if not shared:
        return
    ss.PFlow.run()
    if not ss.PFlow.converged:
        raise CaseError(source, ["andes_q_split: ANDES's power flow did not converge"])
    q = {}
    for kind in ("PV", "Slack"):
        m = getattr(ss, kind)
        q.update({i: float(v) for i, v in zip(m.idx.v, m.q.v)})
    for g in shared:
        g["q_split_mvar"] = q[static_of[g["id"]]["idx"]] * sbase
    raw["system"]["description"] += (f"; reactive split of {len(shared)} generators sharing "
                                     f"{sum(len(gl) > 1 for gl in per_bus.values())} buses as in ANDES's "
                                     f"power flow (andes_q_split)")


def write_case(raw: dict[str, Any], path: str | Path) -> Path:
    """Write case data as TOML or JSON, atomically."""
    import json

    from wadc.sim.results import atomic_write
    path = Path(path)
    if path.suffix == ".json":
        text = json.dumps(raw, indent=1)
    elif path.suffix == ".toml":
        import tomli_w
        text = tomli_w.dumps(_drop_none(raw))
    else:
        raise WadcError(f"cannot write a case as '{path.suffix}': use .toml or .json")
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def _drop_none(obj):
    if isinstance(obj, dict):
        return {k: _drop_none(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [_drop_none(v) for v in obj]
    return obj
