"""Energy function (eqs. 9-13): conservation without damping, decrease with it, estimate vs actual."""

import copy

import numpy as np

from wadc.case.loader import case_from_dict, load_case
from wadc.control.energy import energy_from_measurements, energy_from_results
from wadc.control.loop import NoWideArea, run_closed_loop
from wadc.measurements.pmu import PMUConfig, wide_area_measurements
from wadc.sim.events import BusFault
from wadc.sim.scenario import add_scenario
from wadc.sim.simulator import Simulator
from wadc.sim.system import build_system


def _classical(D):
    raw = load_case("kundur-textbook").model_dump(by_alias=True, exclude={"source", "variant"})
    d = copy.deepcopy(raw)
    for g in d["generator"]:
        g["machine"] = {"model": "GENCLS", "H": g["machine"]["H"], "D": D, "ra": 0.0, "xd1": 0.3}
    for ln in d["line"]:
        ln["r"] = 0.0
    for ld in d["load"]:
        ld["p_zip"] = ld["q_zip"] = {"z": 1.0, "i": 0.0, "p": 0.0}
    return build_system(case_from_dict(d))


def _run(system, t_end=10.0):
    sim = Simulator(system, step=0.005, tol=1e-10)
    sim.add(BusFault(8, 1.0, 1.1))
    return sim.run(t_end)


def test_energy_is_conserved_without_damping():
    res = _run(_classical(0.0))
    e = energy_from_results(res)
    assert e.kinetic.max() > 0.01
    # integration error of the trapezoidal rule at 5 ms against the kinetic energy swing
    assert np.ptp(e.V_G) < 1e-3 * e.kinetic.max()


def test_energy_decreases_with_damping():
    res = _run(_classical(2.0))
    e = energy_from_results(res)
    after = res.t > 1.15
    assert np.all(e.rate()[after] < 1e-6)
    assert e.V_G[-1] < e.V_G[np.argmax(after)] - 0.5 * e.kinetic.max()


def test_estimated_energy_tracks_actual_on_the_wind_system():
    system = build_system(load_case("kundur-wind"))
    sim = Simulator(system, step=1 / 240)
    add_scenario(sim, system.case, "case1-vref")
    meas = wide_area_measurements(system, PMUConfig(latency=0.0))
    log = run_closed_loop(sim, NoWideArea(), 10.0, measurements=meas)
    actual = energy_from_results(sim.results())
    machines = meas.machines
    base = np.array([g.mva_base / system.base_mva for g in system.case.generator])
    M = meas.M / system.base_mva
    farms = [f.id for f in system.case.wind_farm]
    est = energy_from_measurements(log.t, log.frames, machines, M, base, farms,
                                   np.array([f.mva_base / system.base_mva for f in system.case.wind_farm]),
                                   [f.bus for f in system.case.wind_farm], system.frequency_hz)
    ke_actual = np.interp(log.t, actual.t, actual.kinetic)
    assert np.abs(est.kinetic - ke_actual).max() < 0.02 * ke_actual.max()
    # the farm's term uses the same PMU quantities in both (frequency, voltage, P, Q): only sampling differs
    w_actual = np.interp(log.t, actual.t, actual.wind)
    assert np.ptp(w_actual) > 0
    assert np.abs(est.wind - w_actual).max() < 0.1 * np.ptp(w_actual)
