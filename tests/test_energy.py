"""The transient energy function (analysis/energy.py): a function of the state, not an integral of powers.

Known answers: on a lossless network with classical machines and no damping, V is constant along the
motion while KE and PE exchange; damping makes it fall; V = 0 at the equilibrium it is referenced to;
the PMU estimate follows the actual function on the paper's case 2.
"""

import copy

import numpy as np
import pytest

from wadc.analysis.energy import EnergyEstimator, agreement, energy_from_measurements, energy_from_results
from wadc.case.loader import case_from_dict, load_case
from wadc.sim.events import BranchTrip, ParameterChange
from wadc.sim.simulator import Simulator
from wadc.sim.system import build_system
from wadc.studies.paper import Study

TRIP, RECLOSE = 1.0, 1.3


def _classical(d_over_h: float, lossy: bool = False):
    """Kundur's system with GENCLS machines, no controls, r = 0 and loads without conductance.

    The active loads are constant power: a constant-impedance active load is a conductance, and no
    conductance has an exact path-independent energy term; the reactive loads are constant impedance.
    Damping D_i = d H_i keeps D_i / M_i equal, so the COI motion does not feed the relative motion.
    ``lossy``: the lines keep their resistance, active loads are 25 % impedance, 50 % current."""
    raw = load_case("kundur-textbook").model_dump(by_alias=True, exclude={"source", "variant"})
    d = copy.deepcopy(raw)
    for g in d["generator"]:
        H = g["machine"]["H"]
        g["machine"] = {"model": "GENCLS", "H": H, "D": d_over_h * H, "ra": 0.0, "xd1": 0.3}
        for k in ("exciter", "pss", "governor"):
            g.pop(k, None)
    for ln in d["line"]:
        ln["r"] = ln["r"] if lossy else 0.0
    for ld in d["load"]:
        ld["p_zip"] = {"z": 0.25, "i": 0.5, "p": 0.25} if lossy else {"z": 0.0, "i": 0.0, "p": 1.0}
        ld["q_zip"] = {"z": 1.0, "i": 0.0, "p": 0.0}
    return build_system(case_from_dict(d))


def _trip_reclose(system):
    sim = Simulator(system, step=0.005, tol=1e-10)
    sim.add(BranchTrip("L8-9a", TRIP, RECLOSE))
    return sim.run(10.0)


@pytest.fixture(scope="module")
def undamped():
    return _trip_reclose(_classical(0.0))


def test_energy_is_constant_without_damping_while_its_parts_swing(undamped):
    res = undamped
    e = energy_from_results(res)
    before, after = res.t < TRIP, res.t > RECLOSE + 1e-9
    assert np.abs(e.total[before]).max() < 1e-12
    swing = np.ptp(e.kinetic[after])
    assert swing > 1e-4
    assert np.ptp(e.total[after]) < 0.01 * swing
    # kinetic and potential energy exchange
    assert np.ptp(e.potential[after]) > 0.9 * swing
    assert np.corrcoef(e.kinetic[after], e.potential[after])[0, 1] < -0.99
    # the trip put energy into the system and it stays there: an integral of the machines' power
    # along the trajectory (KE + PE cancelling by construction) would stay at zero instead
    assert e.total[after].mean() > 0.5 * e.kinetic[after].max()


def test_conductances_take_the_straight_line_path():
    # transfer and load conductances have no exact energy term; the linear-trajectory term keeps the
    # undamped drift to a few % of the kinetic swing (without it: 58 % here)
    res = _trip_reclose(_classical(0.0, lossy=True))
    e = energy_from_results(res)
    after = res.t > RECLOSE + 1e-9
    assert np.ptp(e.total[after]) < 0.1 * np.ptp(e.kinetic[after])
    assert e.total[after].mean() > 0.5 * e.kinetic[after].max()


def test_energy_falls_with_damping():
    res = _trip_reclose(_classical(0.3))
    e = energy_from_results(res)
    after = res.t > RECLOSE + 1e-9
    V = e.total[after]
    assert np.all(np.diff(V) < 1e-6 * V[0])
    assert V[-1] < 0.5 * V[0]
    # and at the rate the damping torques take it: dV/dt = -sum D_i omega~_i (omega_i - 1) (system base)
    s = res.system
    base = {g.id: g.mva_base / s.base_mva for g in s.case.generator}
    machines = [i for i in s.instances if i.model.role == "machine"]
    D = np.array([i.values["D"] * base[i.name] for i in machines])
    M = np.array([2 * i.values["H"] * base[i.name] for i in machines])
    om = np.column_stack([res[f"{i.name}.omega"] for i in machines])
    rate = -np.sum(D * (om - (om @ M / M.sum())[:, None]) * (om - 1.0), axis=1)
    settled = res.t > RECLOSE + 0.05          # central differences across the reclosing step
    assert np.abs(e.rate()[settled] - rate[settled]).max() < 0.01 * np.abs(rate[settled]).max()


def test_an_injection_off_its_equilibrium_changes_v_as_eq13_says():
    # a load stepping up by dP at bus 7 is the farm's negative-load deviation with the sign turned:
    # dV/dt = -dP omega~_7, omega~_7 the bus frequency against the COI (pu)
    system = _classical(0.0)
    dP = 0.5
    sim = Simulator(system, step=0.005, tol=1e-10)
    sim.add(ParameterChange("L7", "P0", system.by_name["L7"].values["P0"] + dP, 1.0))
    res = sim.run(4.0)
    e = energy_from_results(res)
    machines = [i for i in system.instances if i.model.role == "machine"]
    M = np.array([i.values["H"] for i in machines])
    delta = np.column_stack([res[f"{i.name}.delta"] for i in machines])
    d1 = delta[:, 0]
    theta7 = np.angle(res.V[:, system.bus_position(7)] * np.exp(-1j * d1)) + d1 - delta @ M / M.sum()
    keep = np.concatenate([np.diff(res.t) > 1e-12, [True]])
    t = res.t[keep]
    w7 = np.gradient(theta7[keep], t) / (2 * np.pi * system.frequency_hz)
    rate = np.gradient(e.total[keep], t)
    after = t > 1.05
    assert np.abs(w7[after]).max() > 1e-5
    assert np.abs(rate[after] + dP * w7[after]).max() < 1e-3 * np.abs(dP * w7[after]).max()


def test_estimate_from_pmu_frames_equals_actual_on_the_lossless_case(undamped):
    res = undamped
    est = EnergyEstimator(res.system)
    frames = {c: res[c] if not c.endswith(".angle") else np.deg2rad(res[c + "_deg"]) for c in est.channels}
    e = energy_from_measurements(res.t, frames, est)
    a = energy_from_results(res)
    after = res.t > RECLOSE + 1e-9
    assert np.abs(e.total[after] - a.total[after]).max() < 1e-3 * a.total[after].max()


def test_zero_at_the_equilibrium_for_actual_and_estimate():
    system = build_system(load_case("kundur-wind"))
    sim = Simulator(system, step=1 / 240)
    est = EnergyEstimator(system)
    frame = {c: sim.get(c) for c in est.channels}
    res = sim.run(0.5)
    a = energy_from_results(res)
    assert np.abs(a.total).max() < 1e-9
    # referenced to the operator's power flow, and to a pre-disturbance frame
    assert abs(est(frame).total) < 1e-9
    est.reset(frame)
    assert abs(est(frame).total) < 1e-12
    shifted = dict(frame, **{"G1.omega": frame["G1.omega"] + 1e-3})
    assert est(shifted).kinetic > 0
    # kinetic energy about the centre of inertia: a common speed change carries none
    common = dict(frame, **{f"G{i}.omega": frame[f"G{i}.omega"] + 1e-3 for i in (1, 2, 3, 4)})
    assert abs(est(common).kinetic) < 1e-15


def test_the_reference_is_a_strict_local_minimum_of_the_estimate():
    """At the equilibrium it is referenced to, V has no linear term: each part (network potential, the
    farm's negative-load work) changes linearly when one measured angle moves, and only their sum is the
    Lyapunov function, positive and quadratic both ways (V(2d) = 4 V(d)). A reference off the
    equilibrium, or a term with the wrong sign, leaves a linear part that breaks the symmetry."""
    system = build_system(load_case("kundur-wind"))
    sim = Simulator(system, step=1 / 240)
    est = EnergyEstimator(system)
    frame = {c: sim.get(c) for c in est.channels}
    est.reset(frame)
    d = 0.01
    for ch in [c for c in est.channels if c.endswith(".angle")]:
        v = {k: est(dict(frame, **{ch: frame[ch] + k * d})).total for k in (-2, -1, 1, 2)}
        assert v[1] > 0 and v[-1] > 0, (ch, v)
        assert abs(v[1] - v[-1]) < 0.05 * v[1], (ch, v)       # no linear term
        assert 3.8 < v[2] / v[1] < 4.2, (ch, v)                 # quadratic to 5 %
        assert 3.8 < v[-2] / v[-1] < 4.2, (ch, v)


@pytest.mark.parametrize("farm_mvar", [0.0, 40.0])
def test_the_actual_function_is_stationary_at_its_reference_in_every_direction_and_its_field_term_is_eq9(farm_mvar):
    """The full function on the paper's system (GENROU machines, the farm, ZIP loads, lossy lines), moved off
    its reference s one coordinate at a time: every node's angle and magnitude (internal nodes and buses),
    every speed. s is the power-flow equilibrium, where the gradient of V in a node's angle / magnitude is
    that node's active / reactive power mismatch (zero), so V has no linear term there: V(-e) = V(e) and
    V(2e) = 4 V(e) (the odd part measured at 1e-4 of the even part at e = 1e-3; a term with the wrong
    reference, e.g. the internal EMF's Q ln U or the farm's work dropped, leaves a linear part of the size
    Q^s e, a thousand times the quadratic one). The field energy of eq. 9 by hand from the case data:
    1/2 (S_i/S_b) dE'q^2 / (x_d - x'_d) / omega_b. The shipped farm runs at unity power factor, so its
    Q^s ln(V / V^s) term is zero there; at 40 Mvar it is not."""
    import math
    from wadc.analysis.energy import _actual_function
    raw = load_case("kundur-wind").model_dump(by_alias=True, exclude={"source", "variant"})
    raw["wind_farm"][0]["q_mvar"] = farm_mvar
    case = case_from_dict(raw)
    fn = _actual_function(build_system(case))
    Us, ng, e1q_s = fn.Us, fn.ng, fn.e1q_s
    omega = np.ones(ng)

    def V(U=Us, w=omega, e=e1q_s):
        return sum(float(v[0]) for v in fn.evaluate(U[None], w[None], e[None]).values())
    assert abs(V()) < 1e-12
    eps = 1e-3
    for n in range(Us.size):
        for move in (lambda u, k: u * np.exp(1j * k * eps), lambda u, k: u * (1 + k * eps)):
            v = {}
            for k in (-1, 1, 2):
                U = Us.copy()
                U[n] = move(U[n], k)
                v[k] = V(U)
            assert v[1] > 0 and abs(v[1] - v[-1]) < 1e-2 * v[1], (n, v)
            assert 3.99 < v[2] / v[1] < 4.01, (n, v)
    M = np.array([2 * g.machine["H"] * g.mva_base / case.system.base_mva for g in case.generator])
    for i in range(ng):
        w = omega.copy()
        w[i] += eps
        by_hand = 0.5 * M @ (w - M @ w / M.sum()) ** 2         # KE about the centre of inertia
        assert V(w=w) == pytest.approx(by_hand, rel=1e-9)
    wb = 2 * math.pi * case.system.frequency_hz
    for i, g in enumerate(case.generator):
        e = e1q_s.copy()
        e[i] += 0.02
        by_hand = 0.5 * (g.mva_base / case.system.base_mva) * 0.02 ** 2 / (g.machine["xd"] - g.machine["xd1"]) / wb
        assert V(e=e) == pytest.approx(by_hand, rel=1e-9), g.id


def test_estimator_rejects_a_placement_that_misses_a_source_and_frames_without_its_channels():
    system = build_system(load_case("kundur-wind"))
    with pytest.raises(ValueError, match=r"buses \[3, 4, 14\] carry a machine or wind farm"):
        EnergyEstimator(system, pmu_buses=[1, 2])
    with pytest.raises(ValueError, match=r"\[99\] are not buses"):
        EnergyEstimator(system, pmu_buses=[1, 2, 3, 4, 14, 99])
    est = EnergyEstimator(system, pmu_buses=[1, 2, 3, 4, 7, 9, 14])
    assert "bus7.angle" in est.channels
    with pytest.raises(KeyError, match="lacks channels"):
        est({"G1.omega": 1.0})


def test_estimate_tracks_actual_on_case2():
    # the paper's case 2 (300 ms fault at bus 13) with the PSS: the estimate from the frames the
    # controller received (60 frames/s, default placement) against the simulator's state after clearing
    study = Study()
    run = study.run("case2-fault", "pss")
    actual, est = study.energy(run)
    m = agreement(actual, est, 1.3)
    # measured 0.9997 and 0.015 (session 13); the bounds leave twice the discrepancy, most of which is the
    # field energy the estimate cannot have (E'q is not measured; 6 % of the actual's rms after clearing)
    assert m["corr"] >= 0.999
    assert m["rms_frac"] <= 0.03
    assert np.ptp(actual.total[actual.t > 1.3]) > 0.5 * np.abs(actual.total[actual.t > 1.3]).max()


def test_estimate_tracks_actual_under_realistic_pmus():
    """Same case 2 with PSS, but 30 frames/s, 150 ms latency, 10 % frame loss and 1e-4 measurement noise on
    every channel: the estimate (from what arrives) still follows the simulator's energy after clearing."""
    from wadc.measurements.pmu import PMUConfig
    study = Study()
    run = study.run("case2-fault", "pss", pmu=PMUConfig(rate=30.0, latency=0.15, loss=0.1, noise=1e-4, seed=4))
    actual, est = study.energy(run)
    m = agreement(actual, est, 1.3)
    assert m["corr"] >= 0.998 and m["rms_frac"] <= 0.04, m        # measured 0.9993 and 0.018 (session 13)


def test_agreement_on_traces_with_known_answers():
    """corr and rms_frac of :func:`agreement` on synthetic traces: an exact copy, an offset (rms = offset,
    correlation 1), a scaled copy, a sign flip, and the samples before t_from ignored."""
    from wadc.analysis.energy import EnergyTrace
    t = np.linspace(0.0, 10.0, 601)
    y = np.exp(-0.2 * t) * np.cos(2 * np.pi * 0.6 * t)

    def trace(v):
        z = np.zeros_like(t)
        return EnergyTrace(t, v, z, z, z)
    after = t > 1.0 + 1e-9
    peak = np.abs(y[after]).max()
    assert agreement(trace(y), trace(y), 1.0) == pytest.approx({"corr": 1.0, "rms_frac": 0.0})
    assert agreement(trace(y), trace(y + 0.05), 1.0) == pytest.approx({"corr": 1.0, "rms_frac": 0.05 / peak})
    rms = np.sqrt(np.mean(y[after] ** 2))
    assert agreement(trace(y), trace(2 * y), 1.0) == pytest.approx({"corr": 1.0, "rms_frac": rms / peak})
    assert agreement(trace(y), trace(-y), 1.0)["corr"] == pytest.approx(-1.0)
    wrong_early = np.where(after, y, 100.0)
    assert agreement(trace(y), trace(wrong_early), 1.0) == pytest.approx({"corr": 1.0, "rms_frac": 0.0})


def test_zip_load_work_is_the_straight_line_integral():
    # against quadrature of int_0^1 [P_L(V(x)) dth + Q_L(V(x)) / V(x) dV] dx on the straight line
    from scipy.integrate import quad

    from wadc.analysis.energy import _zip_work
    row = np.array([9.67, 1.0, 1.01, 0.3, 0.5, 0.2, 0.6, 0.3, 0.1])     # P0, Q0, V0, pz, pi, pp, qz, qi, qp
    P0, Q0, V0, pz, pi, pp, qz, qi, qp = row
    Vs, V, dth = 0.98, 0.91, 0.17

    def integrand(x):
        v = Vs + x * (V - Vs)
        r = v / V0
        return (P0 * (pz * r * r + pi * r + pp) * dth + Q0 * (qz * r * r + qi * r + qp) / v * (V - Vs))
    assert _zip_work(row, Vs, V, dth) == pytest.approx(quad(integrand, 0.0, 1.0, epsabs=1e-13)[0], rel=1e-10)
