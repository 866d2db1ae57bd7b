"""Side-by-side with ANDES (an independent simulator) on ANDES's own kundur_full case.

Tolerances from issue 2: rotor speed deviations within 5 % of their peak and rotor-angle differences
within 1 deg over a 20 s run; inter-area and local modes within 1 % in frequency and 0.005 in damping
against ANDES's eigenvalue analysis. ANDES runs with a 1/120 s step here (its default is 1/30 s) so that
its own step error does not dominate the comparison.
"""

import numpy as np
import pytest

andes = pytest.importorskip("andes")

from wadc.analysis.linear import electromechanical_modes, linearize  # noqa: E402
from wadc.case.loader import case_from_dict  # noqa: E402
from wadc.io.andes_import import import_andes  # noqa: E402
from wadc.io.andes_runs import andes_variant, fault_run, wadc_error  # noqa: E402
from wadc.sim.events import BranchTrip, BusFault  # noqa: E402
from wadc.sim.simulator import Simulator  # noqa: E402
from wadc.sim.system import build_system  # noqa: E402

pytestmark = pytest.mark.andes
CASE = "kundur/kundur_full.xlsx"


@pytest.fixture(scope="module")
def wadc_system():
    raw = import_andes(andes.get_case(CASE))
    return build_system(case_from_dict(raw, "kundur_full (imported)"))


def _andes_run(disturbance):
    andes.config_logger(stream_level=40)
    ss = andes.load(andes.get_case(CASE), setup=False, no_output=True, default_config=True)
    if disturbance == "fault":
        ss.add("Fault", {"bus": 8, "tf": 1.0, "tc": 1.1, "xf": 1e-4, "rf": 0.0})
    ss.setup()
    if disturbance == "fault":
        ss.Toggle.u.v[:] = 0
    ss.PFlow.run()
    ss.TDS.config.tf = 20.0
    ss.TDS.config.tstep = 1 / 120
    ss.TDS.config.no_tqdm = 1
    ss.TDS.run()
    ts = ss.dae.ts
    return ts.t, ts.x[:, ss.GENROU.omega.a], ts.x[:, ss.GENROU.delta.a]


def test_importer_maps_every_device(wadc_system):
    s = wadc_system
    assert len(s.bus_ids) == 10
    assert {i.model.name for i in s.instances} == {"GENROU", "EXDC2", "TGOV1", "ZIPLOAD"}
    assert "andes-events" in s.case.scenarios


@pytest.mark.parametrize("disturbance", ["trip", "fault"])
def test_time_domain_agrees_with_andes(wadc_system, disturbance):
    T, om, de = _andes_run(disturbance)
    sim = Simulator(wadc_system)
    sim.add(BusFault(8, 1.0, 1.1, 0.0, 1e-4) if disturbance == "fault" else BranchTrip("Line_8", 2.0))
    res = sim.run(20.0)
    names = [g.id for g in wadc_system.case.generator]
    for k, n in enumerate(names):
        w = np.interp(T, res.t, res[f"{n}.omega"])
        assert np.abs(w - om[:, k]).max() < 0.05 * np.abs(om[:, k] - 1).max(), n
        d = np.interp(T, res.t, res[f"{n}.delta"] - res[f"{names[0]}.delta"])
        assert np.rad2deg(np.abs(d - (de[:, k] - de[:, 0])).max()) < 1.0, n


def one_to_one(ours: list[complex], theirs: list[complex]) -> list[tuple[complex, complex]]:
    """Pairs of eigenvalues matched one to one, nearest pair first: no mode of ANDES's can stand in for two
    of ours (a nearest-neighbour match each way could)."""
    pairs = sorted((abs(a - b), i, j) for i, a in enumerate(ours) for j, b in enumerate(theirs))
    used_i, used_j, out = set(), set(), []
    for _, i, j in pairs:
        if i not in used_i and j not in used_j:
            used_i.add(i)
            used_j.add(j)
            out.append((ours[i], theirs[j]))
    assert len(out) == min(len(ours), len(theirs))
    return out


def test_modes_agree_with_andes_eigenvalues(wadc_system):
    andes.config_logger(stream_level=40)
    ss = andes.load(andes.get_case(CASE), no_output=True, default_config=True)
    ss.PFlow.run()
    ss.EIG.run()
    ref = [complex(v) for v in ss.EIG.mu if 0.4 < abs(complex(v).imag) / (2 * np.pi) < 2.0]
    ref = sorted({complex(round(r.real, 6), round(abs(r.imag), 6)) for r in ref}, key=lambda r: r.imag)
    ours = electromechanical_modes(linearize(wadc_system).modes(), fmin=0.3)
    assert len(ours) == 3
    for a, b in one_to_one([m.eigenvalue for m in ours], ref):
        assert abs(a.imag - b.imag) < 0.01 * b.imag
        assert abs(a.real / abs(a) - b.real / abs(b)) < 0.005


def test_importer_names_unsupported_models(tmp_path):
    from wadc.errors import CaseError
    with pytest.raises(CaseError) as err:
        import_andes(andes.get_case("kundur/kundur_wtdta1.xlsx"))
    msg = str(err.value)
    assert "kundur_wtdta1.xlsx" in msg
    for model in ("REGCA1", "REECA1", "REPCA1", "WTDTA1", "WTARA1", "WTPTA1", "WTTQA1"):
        assert f"ANDES model {model}" in msg


def test_import_andes_cli_writes_a_loadable_case(tmp_path):
    from typer.testing import CliRunner

    from wadc.case.loader import load_case
    from wadc.cli import app
    out = tmp_path / "kf.toml"
    r = CliRunner().invoke(app, ["import-andes", andes.get_case(CASE), "--out", str(out)])
    assert r.exit_code == 0, r.output
    case = load_case(out)
    assert len(case.generator) == 4 and case.generator[0].exciter["model"] == "EXDC2"


def _andes_trip_run(case, dyr=None):
    andes.config_logger(stream_level=40)
    kw = {"addfile": andes.get_case(dyr)} if dyr else {}
    ss = andes.load(andes.get_case(case), no_output=True, default_config=True, **kw)
    ss.PFlow.run()
    ss.TDS.config.tf = 20.0
    ss.TDS.config.tstep = 1 / 120
    ss.TDS.config.no_tqdm = 1
    ss.TDS.run()
    return ss


def _wadc_trip_run(case, dyr=None):
    from wadc.sim.scenario import add_scenario
    raw = import_andes(andes.get_case(case), dyr=andes.get_case(dyr) if dyr else None)
    s = build_system(case_from_dict(raw, case))
    sim = Simulator(s)
    add_scenario(sim, s.case, "andes-events")
    return s, sim.run(20.0)


def test_psse_raw_dyr_classical_machines_agree_with_andes():
    """PSS/E raw + dyr through ANDES's parser (GENCLS machines), the case's line trip: speeds within 1 %."""
    ss = _andes_trip_run("kundur/kundur.raw", "kundur/kundur_gencls.dyr")
    s, res = _wadc_trip_run("kundur/kundur.raw", "kundur/kundur_gencls.dyr")
    om = ss.dae.ts.x[:, ss.GENCLS.omega.a]
    for k, g in enumerate(s.case.generator):
        w = np.interp(ss.dae.ts.t, res.t, res[f"{g.id}.omega"])
        assert np.abs(w - om[:, k]).max() < 0.01 * np.abs(om[:, k] - 1).max()


def test_ieeest_with_torsional_filter_agrees_with_andes():
    """kundur_ieeest.xlsx: IEEEST with A1-A6 = 1 (second-order filters); the stabiliser output itself
    within 1 % of its peak (ANDES's eigenvalues are not used here, see the reference)."""
    ss = _andes_trip_run("kundur/kundur_ieeest.xlsx")
    s, res = _wadc_trip_run("kundur/kundur_ieeest.xlsx")
    vs = ss.dae.ts.y[:, ss.IEEEST.vsout.a[0]]
    name = [i.name for i in s.instances if i.model.name == "IEEEST"][0]
    ours = np.interp(ss.dae.ts.t, res.t, res[f"{name}.vss"])
    assert np.abs(vs).max() > 1e-4
    assert np.abs(ours - vs).max() < 0.01 * np.abs(vs).max()


def test_ieee39_agrees_with_andes():
    """IEEEX1, TGOV1N, IEEEST and GENROU with xl > x''d, side by side with ANDES on its ieee39_full.xlsx,
    through the bundled (converted) ieee39 case: bus-16 fault 1.0-1.1 s, 4 s, ANDES at 1/120 s; and the
    electromechanical modes within 1 % in frequency and 0.005 in damping of ANDES's eigenvalue analysis.

    ANDES 2.0's IEEEX1 means to scale its regulator limits by the terminal voltage (services VRTMAX =
    VRMAX v, VRTMIN = VRMIN v assigned to its LagAntiWindup's bounds), but the block's limiter was built
    before the assignment and keeps VRMAX and VRMIN: ANDES integrates IEEEX1 with constant limits (checked
    below, so that this test says so when ANDES changes). During the fault Vt falls to 0.54-0.63 pu and
    wadc's IEEEX1 holds VR at VRMAX Vt while ANDES's rises to VRMAX: measured speeds 1.85 % of the peak
    deviation and angles 1.32 deg apart (issue 10 asks 1 deg). The same exciters with constant limits
    (VT_LIMITS = 0: what ANDES integrates, and what the importer maps) agree to 0.31 % and 0.15 deg."""
    from wadc.case.loader import load_case
    ref = fault_run("ieee39/ieee39_full.xlsx", 16, 4.0, 1 / 120)
    lim = ref.system.IEEEX1.LA.lim
    assert (lim.upper.name, lim.lower.name) == ("VRMAX", "VRMIN")
    speeds = {}
    for limits in ("scaled", "constant"):
        case = load_case("ieee39")
        for g in case.generator:
            if limits == "constant" and g.exciter and g.exciter["model"] == "IEEEX1":
                g.exciter["VT_LIMITS"] = 0.0
        sim = Simulator(build_system(case))
        sim.add(BusFault(16, 1.0, 1.1, 0.0, 1e-4))
        speeds[limits] = wadc_error(ref, sim.run(4.0))
    speed, angle = speeds["constant"]
    assert speed < 0.01 and angle < 0.5
    speed, angle = speeds["scaled"]
    assert speed < 0.02 and angle < 1.5

    s = build_system(load_case("ieee39"))
    ss2 = andes.load(andes.get_case("ieee39/ieee39_full.xlsx"), setup=True, no_output=True, default_config=True)
    ss2.PFlow.run()
    ss2.EIG.run()
    theirs = [m for m in ss2.EIG.mu if m.imag > 0 and 0.1 <= m.imag / (2 * np.pi) <= 2.5 and -m.real / abs(m) < 0.3]
    ours = electromechanical_modes(linearize(s).modes(), fmin=0.1, fmax=2.5)
    ours = [m for m in ours if m.damping_ratio < 0.3]
    assert len(ours) == len(theirs) == 9
    for a, b in one_to_one([m.eigenvalue for m in ours], [complex(q) for q in theirs]):
        assert abs(a.imag - b.imag) < 0.01 * b.imag
        assert abs(a.real / abs(a) - b.real / abs(b)) < 0.005


def _fault_side_by_side(path, bus, t_end, system=None, tstep=1 / 120):
    """Max speed difference / peak deviation and max relative-angle difference (deg) against ANDES at
    ``tstep`` (1/120 s), for a 0.1 s bolted fault at ``bus`` from 1.0 s (the case's own events disabled)."""
    ref = fault_run(path, bus, t_end, tstep)
    s = system or build_system(case_from_dict(import_andes(andes.get_case(path)), path))
    sim = Simulator(s)
    sim.add(BusFault(bus, 1.0, 1.1, 0.0, 1e-4))
    res = sim.run(t_end)
    speed, angle = wadc_error(ref, res)
    return speed, angle, ref.system, res


def test_exst1_agrees_with_andes():
    """EXST1 on ANDES's kundur_exst1.xlsx (four EXST1 exciters): bus-8 fault, 10 s; and the exciter
    outputs themselves (measured: speeds 0.05 % of the peak, angles 0.02 deg, Efd 1.3 % of its swing)."""
    speed, angle, ss, res = _fault_side_by_side("kundur/kundur_exst1.xlsx", 8, 10.0)
    assert speed < 0.02 and angle < 1.0
    vout = ss.dae.ts.y[:, ss.EXST1.vout.a]
    ours = np.column_stack([np.interp(ss.dae.ts.t, res.t, res[f"{g}.exc.efd"]) for g in ss.GENROU.name.v])
    assert np.abs(ours - vout).max() < 0.03 * np.abs(vout - vout[0]).max()


def _andes_variant(tmp_path, path, edit):
    """A copy of an ANDES xlsx case with its sheets edited by ``edit(sheets)`` (dict name -> DataFrame):
    how a model the shipped cases do not use on Kundur is put side by side with ANDES."""
    return andes_variant(path, edit, tmp_path / "variant.xlsx")


def _exciter_side_by_side(path, model, bus=8, t_end=10.0, tstep=1 / 120):
    """Speed and angle differences as ``_fault_side_by_side``, and the largest Efd difference over the run
    and after the fault window (from 1.3 s), both relative to the largest Efd swing."""
    speed, angle, ss, res = _fault_side_by_side(path, bus, t_end, tstep=tstep)
    T = ss.dae.ts.t
    vout = ss.dae.ts.y[:, getattr(ss, model).vout.a]
    ours = np.column_stack([np.interp(T, res.t, res[f"{g}.exc.efd"]) for g in ss.GENROU.name.v])
    err = np.abs(ours - vout).max(axis=1) / np.abs(vout - vout[0]).max()
    return speed, angle, err.max(), err[T > 1.3].max()


def test_esdc2a_agrees_with_andes():
    """ESDC2A on ANDES's kundur_esdc2a.xlsx: bus-8 fault, 5 s, ANDES at 1/480 s. ANDES 2.0's ESDC2A feeds the
    bus voltage itself, not its TR sensing lag, to the error signal, and the importer reproduces that (TR = 0).
    At ANDES's 1/120 s the comparison measures ANDES's own step error (its non-windup limiter is applied after
    each step's solve, so the exciter integrates the unlimited regulator output within it): speeds 3.4 % there,
    1.0 % at 1/480 s (measured: angles 0.27 deg, Efd 8.0 % of its swing during the fault, where VRMAX Vt moves
    with the collapsed Vt and wadc applies it one 5 ms step late, 1.4 % after it)."""
    speed, angle, efd, efd_after = _exciter_side_by_side("kundur/kundur_esdc2a.xlsx", "ESDC2A", t_end=5.0,
                                                          tstep=1 / 480)
    assert speed < 0.02 and angle < 1.0 and efd_after < 0.03 and efd < 0.12


def test_exdc2_efd_gap_is_andes_step_error():
    """EXDC2 on kundur_full: Efd differs 9.0 % of its swing from ANDES at 1/120 s, all of it while the
    regulator sits on VRMAX during the fault: ANDES applies its anti-windup limit after each step's solve,
    so within the step its exciter integrates the unlimited VR (its Efd rises 17 % faster than its own
    equation with VR = VRMAX gives). The gap shrinks with ANDES's step (measured 9.0 %, 2.9 %, 1.2 % at
    1/120, 1/480, 1/1920 s; speeds 1.4 %, 0.44 %, 0.20 %), wadc's does not move. At 1/480 s, 5 s:
    speeds 0.44 %, angles 0.13 deg, Efd 2.9 %."""
    speed, angle, efd, _ = _exciter_side_by_side("kundur/kundur_full.xlsx", "EXDC2", t_end=5.0, tstep=1 / 480)
    assert speed < 0.01 and angle < 0.3 and efd < 0.04


def test_ieeet1_agrees_with_andes(tmp_path):
    """IEEET1 on kundur_full.xlsx with its EXDC2 exciters turned into IEEET1 (same gains; no lead-lag
    there, VRMAX = 0 on one of them to exercise 'no limit'): bus-8 fault, 10 s. Measured: speeds 1.4 % of
    the peak deviation, angles 0.41 deg, Efd 9.2 % of its swing (at the fault clearing; EXDC2 on the
    unedited case, the same kernel: 9.0 %)."""
    def edit(sheets):
        e = sheets.pop("EXDC2")
        e = e.drop(columns=["TC", "TB"]).rename(columns={"KF1": "KF", "TF1": "TF"})
        e["Switch"] = 0
        e.loc[e.index[0], "VRMAX"] = 0.0
        sheets["IEEET1"] = e
    path = _andes_variant(tmp_path, "kundur/kundur_full.xlsx", edit)
    speed, angle, efd, _ = _exciter_side_by_side(path, "IEEET1")
    assert speed < 0.02 and angle < 1.0 and efd < 0.1


def _ieeeg1_side_by_side(tmp_path, rate_limit, tstep):
    """kundur_ieeeg1.xlsx (IEEEG1_3 drives GENROU_3 and, from its low-pressure output, GENROU_4: ANDES's
    syn2), unmodified or with the valve rate limits set to +-``rate_limit``: speeds, angles, and the
    largest difference of each governor's high-pressure output and of IEEEG1_3's low-pressure one (on the
    system base), relative to its swing."""
    path = "kundur/kundur_ieeeg1.xlsx"
    if rate_limit is not None:
        def edit(sheets):
            sheets["IEEEG1"]["UO"], sheets["IEEEG1"]["UC"] = rate_limit, -rate_limit
        path = _andes_variant(tmp_path, path, edit)
    speed, angle, ss, res = _fault_side_by_side(path, 8, 10.0, tstep=tstep)
    T = ss.dae.ts.t
    names = dict(zip(ss.GENROU.idx.v, ss.GENROU.name.v))
    sn = dict(zip(ss.GENROU.idx.v, np.array(ss.GENROU.Sn.v) / ss.config.mva))
    g3 = list(ss.IEEEG1.syn2.v).index(4)
    assert ss.IEEEG1.syn2.v[g3] == 4 and names[4] not in {names[k] for k in ss.IEEEG1.syn.v}

    def rel(theirs, ours):
        return np.abs(ours - theirs).max() / np.abs(theirs - theirs[0]).max()
    pout = ss.dae.ts.y[:, ss.IEEEG1.pout.a]
    pm = max(rel(pout[:, j], np.interp(T, res.t, res[f"{names[k]}.gov.tm"]) * sn[k])
             for j, k in enumerate(ss.IEEEG1.syn.v))
    # the second machine's mechanical power is the low-pressure output, on its own base
    plp = ss.dae.ts.y[:, ss.IEEEG1.PLP.a[g3]]
    lp = rel(plp, np.interp(T, res.t, res[f"{names[ss.IEEEG1.syn.v[g3]]}.gov.tm2"]) * sn[4])
    assert np.allclose(res[f"{names[ss.IEEEG1.syn.v[g3]]}.gov.tm2"][0], 7.0 * ss.config.mva / 900.0)
    return speed, angle, pm, lp


def test_ieeeg1_two_machines_agrees_with_andes(tmp_path):
    """IEEEG1 on ANDES's kundur_ieeeg1.xlsx, unmodified: its third governor drives generator 3 from the
    high-pressure fractions (K1 = 0.2, K3 = 0.3) and generator 4 from the low-pressure ones (K6 = 0.2,
    K8 = 0.3; ANDES's syn2); bus-8 fault, 10 s. With the case's valve rate limits (0.1 pu/s on the 1800 MVA
    turbine, reached for most of the run: a relay whose switching instants ANDES places up to a step
    late) the difference is ANDES's step error: at 1/120 s speeds 2.0 % of the peak deviation, angles
    0.43 deg, high-pressure outputs 9.3 %, the low-pressure output 2.6 % of their swings; at 1/480 s 0.65 %,
    0.13 deg, 2.8 %, 0.78 % (checked here). With the rate limits widened (UO = -UC = 100 pu/s, never
    reached) the linear governor at 1/120 s: speeds 1.5 %, angles 0.41 deg, high-pressure outputs 1.9 %,
    low-pressure 3.0 % (EXDC2's step error, as on kundur_full with TGOV1: 1.4 %)."""
    speed, angle, pm, lp = _ieeeg1_side_by_side(tmp_path, None, 1 / 480)
    print(f"IEEEG1 limited, ANDES 1/480 s: speed {speed:.4f}, angle {angle:.3f} deg, pm {pm:.4f}, lp {lp:.4f}")
    assert speed < 0.01 and angle < 0.3 and pm < 0.06 and lp < 0.02
    speed, angle, pm, lp = _ieeeg1_side_by_side(tmp_path, 100.0, 1 / 120)
    print(f"IEEEG1 linear, ANDES 1/120 s: speed {speed:.4f}, angle {angle:.3f} deg, pm {pm:.4f}, lp {lp:.4f}")
    assert speed < 0.02 and angle < 1.0 and pm < 0.03 and lp < 0.045


def test_exac1_agrees_with_andes(tmp_path):
    """EXAC1 on kundur_full.xlsx with its EXDC2 exciters turned into EXAC1 (same regulator and exciter
    constants, rectifier loading KC = 0.1 and, on one machine, demagnetisation KD = 0.05; the shipped
    ieee14_exac1 runs in test_ieee14_stock_cases_agree_with_andes): bus-8 fault, 10 s. Measured: speeds 1.4 % of the peak deviation,
    angles 0.30 deg, Efd 4.9 % of its swing after the fault window and 17 % during it (EXDC2 on the unedited
    case: 5.8 % and 9.0 %)."""
    def edit(sheets):
        e = sheets.pop("EXDC2").rename(columns={"KF1": "KF", "TF1": "TF"})
        e["KC"], e["KD"] = 0.1, 0.0
        e.loc[e.index[0], "KD"] = 0.05
        e["VRMIN"] = 0.0
        sheets["EXAC1"] = e
    path = _andes_variant(tmp_path, "kundur/kundur_full.xlsx", edit)
    speed, angle, efd, efd_after = _exciter_side_by_side(path, "EXAC1")
    assert speed < 0.02 and angle < 1.0 and efd_after < 0.06 and efd < 0.2


def test_esst3a_agrees_with_andes():
    """ESST3A on ANDES's kundur_esst3a.xlsx: bus-8 fault, 10 s. Measured: speeds 0.05 % of the peak
    deviation, angles 0.014 deg, Efd 5.8 % of its swing after the fault window and 13 % during it."""
    speed, angle, efd, efd_after = _exciter_side_by_side("kundur/kundur_esst3a.xlsx", "ESST3A")
    assert speed < 0.01 and angle < 0.1 and efd_after < 0.08 and efd < 0.2


def test_ieesgo_agrees_with_andes(tmp_path):
    """IEESGO on kundur_full.xlsx with its TGOV1 governors turned into IEESGO (K1 = 180 on ANDES's system
    base, 20 on the 900 MVA machine base; reheat K2 = 0.7, crossover K3 = 0.4; the shipped IEESGO cases
    need ESST3A with TA = 0): bus-8 fault, 10 s. Measured: speeds 1.6 % of the peak deviation, angles
    0.42 deg, mechanical power 2.5 % of its swing (the EXDC2 exciters' share, as with IEEEG1)."""
    import pandas as pd

    def edit(sheets):
        g = sheets.pop("TGOV1")
        sheets["IEESGO"] = pd.DataFrame({
            "idx": g["idx"], "u": 1, "name": g["name"], "syn": g["syn"], "Tn": 0.0, "wref0": 1.0,
            "T1": 0.1, "T2": 1.0, "T3": 2.0, "T4": 0.3, "T5": 5.0, "T6": 0.5, "K1": 180.0, "K2": 0.7,
            "K3": 0.4, "PMAX": 1.0, "PMIN": 0.0}, index=g.index)
    path = _andes_variant(tmp_path, "kundur/kundur_full.xlsx", edit)
    speed, angle, ss, res = _fault_side_by_side(path, 8, 10.0)
    pout = ss.dae.ts.y[:, ss.IEESGO.pout.a]
    rows = [ss.GENROU.idx.v.index(i) for i in ss.IEESGO.syn.v]
    sn = np.array([ss.GENROU.Sn.v[r] for r in rows]) / ss.config.mva
    ours = np.column_stack([np.interp(ss.dae.ts.t, res.t, res[f"{ss.GENROU.name.v[r]}.gov.tm"]) for r in rows]) * sn
    pm = np.abs(ours - pout).max() / np.abs(pout - pout[0]).max()
    assert speed < 0.02 and angle < 1.0 and pm < 0.035


def _output_error(ss, res, model, out, ours, events=(1.0, 1.1)):
    """Largest difference of a device output (ANDES ``model.out`` against wadc's ``<machine>.<ours>``)
    relative to its largest swing, away from the event instants (which the two record differently)."""
    m = getattr(ss, model)
    T = ss.dae.ts.t
    keep = np.all([np.abs(T - te) > 2e-3 for te in events], axis=0)
    names = dict(zip(ss.GENROU.idx.v, ss.GENROU.name.v))
    syn = list(m.syn.v) if hasattr(m, "syn") else None
    if syn is None:      # a stabiliser: through its exciter
        exc = {i: s_ for mdl in ss.models.values() if getattr(mdl, "group", "") == "Exciter" and mdl.n
               for i, s_ in zip(mdl.idx.v, mdl.syn.v)}
        syn = [exc[a] for a in m.avr.v]
    theirs = ss.dae.ts.y[:, getattr(m, out).a]
    mine = np.column_stack([np.interp(T, res.t, res[f"{names[k]}.{ours}"]) for k in syn])
    swing = np.abs(theirs - theirs[0]).max()
    return np.abs(mine - theirs)[keep].max() / swing, swing


# ANDES's stock ieee14 dynamic cases, imported unmodified: ESST3A with TA = 0 and TGOV1 valves on their VMIN
# (ieee14_full), ST2CUT and IEEEST stabilisers (ieee14.json), ESST4B, EXAC4, EXAC1, IEESGO. Bus-9 fault,
# 1.0-1.1 s, 4 s. Issue-10 targets: speeds within 2 % of the peak deviation, angles within 1 deg. Measured
# (this session): speeds 0.06-0.37 %, angles 0.01-0.10 deg; before the limiter fix in wadc.sim.dae (a state
# held at its limit by a matrix built across it) ieee14_full's speeds were 6.3 % off.
IEEE14_STOCK = {
    "ieee14/ieee14_full.xlsx": None,
    "ieee14/ieee14.json": ("ST2CUT", "vsout", "pss.vss", 0.05),
    "ieee14/ieee14_esst4b.xlsx": ("ESST4B", "vout", "exc.efd", 0.01),
    # EXAC4's Efd swings 6.5 pu onto its output limit during the fault: 5.8 % there, 0.15 % after 1.3 s
    "ieee14/ieee14_exac4.xlsx": ("EXAC4", "vout", "exc.efd", 0.08),
    "ieee14/ieee14_exac1.xlsx": None,
    "ieee14/ieee14_ieesgo.xlsx": None,
}


@pytest.mark.parametrize("path", list(IEEE14_STOCK))
def test_ieee14_stock_cases_agree_with_andes(path):
    speed, angle, ss, res = _fault_side_by_side(path, 9, 4.0)
    print(f"{path}: speed {speed:.4f} angle {angle:.3f} deg")
    assert speed < 0.02 and angle < 1.0
    check = IEEE14_STOCK[path]
    if check is not None:
        model, out, ours, tol = check
        err, swing = _output_error(ss, res, model, out, ours)
        print(f"  {model}.{out}: {err:.4f} of its swing {swing:.4f}")
        assert swing > 1e-3 and err < tol


def test_st2cut_agrees_with_andes():
    """ST2CUT (speed input, three lead-lags) on ANDES's kundur_st2cut.xlsx with its EXDC2 exciters: bus-8
    fault, 5 s, ANDES at 1/480 s (the EXDC2 step error above). Measured: the stabiliser output within 1 %
    of its peak, speeds 0.4 %."""
    speed, angle, ss, res = _fault_side_by_side("kundur/kundur_st2cut.xlsx", 8, 5.0, tstep=1 / 480)
    err, swing = _output_error(ss, res, "ST2CUT", "vsout", "pss.vss")
    print(f"ST2CUT: speed {speed:.4f} angle {angle:.3f} vss {err:.4f} of {swing:.4f}")
    assert speed < 0.01 and angle < 0.3 and swing > 1e-3 and err < 0.02


def test_ei33_agrees_with_andes(tmp_path):
    """EI_33 (528 buses, 84 machines; GENROU, GENCLS, IEEEX1, EXST1, IEEET1, EXAC1, EXAC4, ESST4B, TGOV1,
    IEEEG1, IEESGO) with the one modification ANDES needs to initialise it (benchmarks/scale.py VARIANTS:
    IEEEG1_9's K6 = 0.42 set to 0, its Toggle dropped): fault at its most connected bus, 4 s, ANDES at
    1/240 s. ANDES's initialisation of the unmodified case fails on IEEEG1_9's output (checked). The
    remaining difference is ANDES's step error: at 1/120 s its anti-windup lets IEEEX1_1's regulator
    overshoot VRMAX within a step, and Efd rises 50 % faster than VRMAX/TE for 50 ms after the fault
    (measured, 10 s: wadc at 5 ms against ANDES at 1/120 s 1.7 % of the peak speed deviation, 1/480 s
    0.52 % / 0.11 deg; before the importer kept ANDES's constant IEEEX1 limits 2.3 % / 0.49 deg). This
    run, measured: 0.94 % / 0.20 deg (with the IEEEX1 limits scaled by Vt: 1.7 % / 0.35 deg)."""
    import importlib.util
    from pathlib import Path
    spec = importlib.util.spec_from_file_location("scale", Path(__file__).parents[1] / "benchmarks" / "scale.py")
    scale = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(scale)
    andes.config_logger(stream_level=50)        # its own report of the failure below
    ss = andes.load(andes.get_case("ei/EI_33.xlsx"), no_output=True, default_config=True)
    ss.PFlow.run()
    ss.TDS.init()
    assert not ss.TDS.test_init()
    assert abs(ss.dae.g[ss.IEEEG1.pout.a[list(ss.IEEEG1.idx.v).index("IEEEG1_9")]]) > 100    # 112 pu
    andes.config_logger(stream_level=40)
    path = andes_variant("ei/EI_33.xlsx", scale.VARIANTS["EI_33"][0], tmp_path / "EI_33.xlsx")
    ref = fault_run(path, None, 4.0, 1 / 240)
    s = build_system(case_from_dict(import_andes(path), path))
    assert "IEEEX1" in s.case.system.description and "VT_LIMITS = 0" in s.case.system.description
    sim = Simulator(s)
    sim.add(BusFault(int(ref.bus), 1.0, 1.1, 0.0, 1e-4))
    speed, angle = wadc_error(ref, sim.run(4.0))
    print(f"EI_33: speed {speed:.4f} angle {angle:.3f} deg")
    # issue 10's 2 % / 1 deg, and bounds that the scaled IEEEX1 limits fail (1.7 % / 0.35 deg, measured)
    assert len(ref.names) == 84 and speed < 0.013 and angle < 0.28


def _three_on_bus_3(sheets) -> None:
    """Kundur's G3 (900 MVA, 7 pu) split into three machines of 100, 100 and 700 MVA on bus 3, each on its
    own PV generator (as GB's bus 408: three PV machines holding one voltage); the new two without
    controllers, so that they keep their field voltage and mechanical power in both engines."""
    import pandas as pd
    pv, gr = sheets["PV"], sheets["GENROU"]
    k = pv.index[pv["idx"] == 3][0]
    rows = []
    for idx, sn, p0 in ((3, 700, 5.0), (31, 100, 1.0), (32, 100, 1.0)):
        r = pv.loc[k].copy()
        r["idx"], r["Sn"], r["p0"] = idx, sn, p0
        rows.append(r)
    sheets["PV"] = pd.concat([pv.drop(index=k), pd.DataFrame(rows)], ignore_index=True).rename_axis(pv.index.name)
    j = gr.index[gr["idx"] == 3][0]
    rows = []
    for idx, sn in ((3, 700), (31, 100), (32, 100)):
        r = gr.loc[j].copy()
        r["idx"], r["name"], r["gen"], r["Sn"] = idx, f"GENROU_{idx}", idx, sn
        rows.append(r)
    sheets["GENROU"] = pd.concat([gr.drop(index=j), pd.DataFrame(rows)], ignore_index=True).rename_axis(gr.index.name)


def test_andes_q_split_gives_andes_operating_point(tmp_path):
    """Three PV machines on one bus: the power flow fixes only their total reactive power. wadc shares it
    by rating, ANDES as its Newton step falls; with ``andes_q_split`` the import keeps ANDES's split and
    every machine starts at ANDES's rotor angle, and a split given for only part of a bus is refused."""
    from wadc.errors import CaseError
    path = andes_variant(CASE, _three_on_bus_3, tmp_path / "three.xlsx")
    andes.config_logger(stream_level=40)
    ss = andes.load(path, no_output=True, default_config=True)
    ss.PFlow.run()
    q_andes = dict(zip(ss.PV.idx.v, ss.PV.q.v))
    ss.TDS.init()
    ref = {str(n): float(d) for n, d in zip(ss.GENROU.name.v, ss.GENROU.delta.v)}

    def start_angles(raw):
        s = build_system(case_from_dict(raw, path))
        return {n: float(s.x0[s.state_names.index(f"{n}.delta")]) for n in ref}, s

    raw = import_andes(path, andes_q_split=True)
    split = {g["id"]: g.get("q_split_mvar") for g in raw["generator"]}
    assert split["GENROU_1"] is None and split["GENROU_2"] is None        # alone on their bus
    for idx in (3, 31, 32):
        assert split[f"GENROU_{idx}"] == pytest.approx(q_andes[idx] * 100.0, abs=1e-6)
    kept, s = start_angles(raw)
    q_bus = sum(s.pf.gen_q[[g.id for g in s.case.generator].index(f"GENROU_{i}")] for i in (3, 31, 32))
    assert q_bus == pytest.approx(sum(q_andes[i] for i in (3, 31, 32)), abs=1e-4)     # ANDES's tol 1e-6
    assert max(abs(np.degrees(kept[n] - ref[n])) for n in ref) < 1e-3
    by_rating, _ = start_angles(import_andes(path))
    # without the option the split differs (by rating against ANDES's): the check above is not vacuous
    assert max(abs(np.degrees(by_rating[n] - ref[n])) for n in ("GENROU_31", "GENROU_32")) > 1.0
    for g in raw["generator"]:
        if g["id"] == "GENROU_31":
            del g["q_split_mvar"]
    with pytest.raises(CaseError, match="bus 3, field 'q_split_mvar'.*GENROU_31"):
        build_system(case_from_dict(raw, path))


def test_npcc_modes_agree_with_andes_eigenvalues():
    """Issue 10's eigenvalue target on ANDES's 140-bus npcc.xlsx (48 GENROU with exciters and governors),
    imported with ANDES's reactive split (andes_q_split, the same operating point): every oscillatory mode
    of 0.1-2.5 Hz with damping ratio below 0.3, in both engines (all 42 are electromechanical), matched one
    to one, nearest eigenvalue first, within 1 % in frequency and 0.005 in damping ratio of ANDES's EIG.
    Measured (benchmarks/eig_vs_andes.py, 2026-12-15): 42 of 42 matched, worst 1.7e-5 % and 5e-8."""
    path = andes.get_case("npcc/npcc.xlsx")
    s = build_system(case_from_dict(import_andes(path, andes_q_split=True), "npcc"))
    andes.config_logger(stream_level=40)
    ss = andes.load(path, setup=True, no_output=True, default_config=True)
    ss.PFlow.run()
    ss.EIG.run()
    theirs = [complex(m) for m in ss.EIG.mu
              if m.imag > 0 and 0.1 <= m.imag / (2 * np.pi) <= 2.5 and -m.real / abs(m) < 0.3]
    ours = [m.eigenvalue for m in electromechanical_modes(linearize(s).modes(), fmin=0.1, fmax=2.5)
            if m.damping_ratio < 0.3]
    assert len(ours) == len(theirs) == 42
    for a, b in one_to_one(ours, theirs):
        assert abs(a.imag - b.imag) < 0.01 * b.imag
        assert abs(a.real / abs(a) - b.real / abs(b)) < 0.005
