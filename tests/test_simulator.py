"""Simulator behaviour: events at exact times, stepping, divergence, results files."""

import math

import numpy as np
import pandas as pd
import pytest

from wadc.errors import LossOfSynchronism, SimulationDiverged
from wadc.sim.events import BranchTrip, BusFault, InputPulse, InputSeries, InputStep, ParameterChange, \
    disturbance_end
from wadc.sim.simulator import Simulator


def test_fault_applied_and_cleared_at_exact_times(textbook):
    s = textbook("st1a-pss")
    sim = Simulator(s, step=0.005)
    sim.add(BusFault(bus=8, t_on=1.0023, t_off=1.0977))
    res = sim.run(1.5)
    v8 = res["bus8.v"]
    on = np.flatnonzero(np.isclose(res.t, 1.0023))
    off = np.flatnonzero(np.isclose(res.t, 1.0977))
    assert len(on) == 2 and len(off) == 2           # before and after each event
    assert v8[on[0]] > 0.9 and v8[on[1]] < 0.01
    assert v8[off[0]] < 0.01 and v8[off[1]] > 0.5
    assert [label for _, label in sim.log] == ["fault on bus 8", "fault cleared at bus 8"]


def test_stepped_equals_continuous(textbook):
    s = textbook("st1a-pss")
    a = Simulator(s)
    a.add(BusFault(8, 1.0, 1.1))
    ra = a.run(5.0)
    b = Simulator(s)
    b.add(BusFault(8, 1.0, 1.1))
    k = 0
    while b.t < 5.0 - 1e-9:
        k += 1
        b.advance(k * 0.02)
    rb = b.results()
    assert np.abs(np.interp(ra.t, rb.t, rb["G1.omega"]) - ra["G1.omega"]).max() < 1e-6


def test_set_input_in_the_loop_moves_the_plant(textbook):
    s = textbook("st1a-pss")
    sim = Simulator(s)
    sim.advance(0.5)
    q0 = sim.get("G1.Qe")
    sim.set("G1.exc.vaux", 0.05)
    sim.advance(1.5)
    assert sim.get("G1.Qe") > q0 + 0.05
    with pytest.raises(KeyError, match="not a settable input"):
        sim.set("G1.omega", 1.0)
    with pytest.raises(KeyError, match="unknown quantity"):
        sim.get("G9.omega")
    with pytest.raises(KeyError, match="with spaces"):
        sim.get("G1.omega-G3.omega")
    with pytest.raises(KeyError, match="integer id"):
        s.bus_position("8")
    with pytest.raises(ValueError, match="at t = 1.5 s already"):
        sim.advance(1.0)


def test_one_name_for_a_quantity_in_get_results_and_linearize(textbook):
    """bus<ID>.angle (rad) / .angle_deg and branch:<name>.p (pu) / <name>.p_mw name the same quantity in
    Simulator.get, Results[...] and linearize's outputs, each in its own unit."""
    from wadc.analysis.linear import linearize
    s = textbook("st1a-pss")
    sim = Simulator(s)
    sim.add(BusFault(bus=8, t_on=0.5, t_off=0.6))
    r = sim.run(1.0)
    base = s.case.system.base_mva
    pairs = (("bus8.angle", "bus8.angle_deg", np.rad2deg(1.0)), ("branch:L7-8a.p", "L7-8a.p_mw", base),
             ("branch:L7-8a.q", "L7-8a.q_mvar", base))
    for pu, unit, scale in pairs:
        assert sim.get(unit) == pytest.approx(sim.get(pu) * scale, rel=1e-12)
        assert r[unit][-1] == pytest.approx(sim.get(unit), rel=1e-9)
        assert np.allclose(r[pu] * scale, r[unit], rtol=1e-12, atol=1e-12)
    lm = linearize(s, inputs=["G1.exc.vref"], outputs=["branch:L7-8a.p", "L7-8a.p_mw"])
    C = np.asarray(lm.C.todense() if hasattr(lm.C, "todense") else lm.C)
    assert np.allclose(C[1], base * C[0], rtol=1e-6, atol=1e-9) and np.abs(C[0]).max() > 0
    with pytest.raises(KeyError, match="did you mean 'G1.omega'"):
        r.state("G1.omegaa")
    assert np.array_equal(r["bus8.v"], np.abs(r.V[:, s.bus_position(8)]))
    for name in ("bus08.v", "bus+8.v"):         # an id spelled otherwise is no bus (it read a branch's Q)
        with pytest.raises(KeyError):
            r[name]
        with pytest.raises(KeyError):
            sim.get(name)


def test_whole_number_times_run_the_float_kernel_and_loss_of_synchronism_cuts_the_results(textbook):
    s = textbook("st1a-pss")
    a, b = Simulator(s), Simulator(s)
    seen = []
    kernels, integrate = a._kernels, a._kernels.integrate

    class Recording:        # the compiled kernels are chosen by argument type: every time must reach them a float
        def __getattr__(self, name):
            return getattr(kernels, name)

        def integrate(self, t, t_end, *rest):
            seen.append((type(t), type(t_end)))
            return integrate(t, t_end, *rest)
    a._kernels = Recording()
    a.add(BusFault(bus=8, t_on=1, t_off=2 - 0.9))
    b.add(BusFault(bus=8, t_on=1.0, t_off=1.1))
    ra, rb = a.run(2), b.run(2.0)
    assert seen and set(seen) == {(float, float)}
    assert np.array_equal(ra.t, rb.t) and np.array_equal(ra.Z, rb.Z)
    sim = Simulator(s)
    sim.add(BusFault(bus=7, t_on=1.0, t_off=1.8, x=1e-4))      # held far past the critical clearing time
    with pytest.raises(LossOfSynchronism) as err:
        sim.run(10.0)
    res = err.value.results
    assert res.t[-1] == pytest.approx(err.value.time) and res.t[-1] < 2.5


def test_to_pandas_hands_out_the_callers_own_frame(textbook, tmp_path):
    r = Simulator(textbook("st1a-pss")).run(0.1)
    df = r.to_pandas()
    df["G1.omega"] = 0.0
    df["extra"] = 1.0
    assert "extra" not in r.to_pandas() and r.to_pandas()["G1.omega"].iloc[-1] == pytest.approx(1.0, abs=1e-3)
    r.save(tmp_path / "r.csv")
    assert "extra" not in pd.read_csv(tmp_path / "r.csv")


def test_reference_pulse_and_step(textbook):
    s = textbook("st1a-pss")
    sim = Simulator(s)
    v0 = sim.get("G2.exc.vref")
    sim.add(InputPulse("G2.exc.vref", 0.3, 1.0, 0.3), InputStep("G1.exc.vref", 0.01, 2.0, relative=True))
    sim.advance(1.1)
    assert math.isclose(sim.get("G2.exc.vref"), v0 + 0.3)
    sim.advance(2.5)
    assert math.isclose(sim.get("G2.exc.vref"), v0)
    assert sim.get("G1.exc.vref") > s.w0[s.input_slots["G1.exc.vref"]]


def test_line_trip_and_reclose_restore_operating_point(textbook):
    s = textbook("st1a-pss+governors")
    sim = Simulator(s)
    sim.add(BranchTrip("L8-9a", 1.0, t_reclose=1.2))
    res = sim.run(30.0)
    p = res.to_pandas()["L8-9a.p_mw"].to_numpy()
    assert abs(p[0]) > 50 and np.any(p == 0.0)
    assert abs(p[-1] - p[0]) < 5.0


def test_parameter_change(textbook):
    s = textbook("st1a-pss")
    sim = Simulator(s)
    P, r, c = sim.parameter_cell("G1.pss", "KS")
    saved = P[r, c]
    sim.add(ParameterChange("G1.pss", "KS", 0.0, 0.5))
    sim.advance(0.6)
    P_run, _, _ = sim.parameter_cell("G1.pss", "KS")
    assert P_run[r, c] == 0.0 and P[r, c] == saved       # the run's copy changed, the built system did not
    with pytest.raises(KeyError, match="no parameter"):
        sim.parameter_cell("G1.pss", "K9")


def test_divergence_reports_time_equation_and_keeps_results(textbook):
    s = textbook("manual")
    sim = Simulator(s)
    sim.add(ParameterChange("G1", "H", 1e-9, 0.5), BusFault(7, 0.5, None))
    try:
        with pytest.raises(SimulationDiverged) as err:
            sim.run(3.0)
    finally:
        s.tables["GENROU"][0][0, 0] = 6.5
    e = err.value
    assert 0.5 <= e.time <= 3.0
    assert e.equation == "d/dt G1.omega"        # the swing equation of the machine without inertia
    assert len(e.results) > 50 and e.results.t[-1] <= e.time


def test_event_validation(textbook):
    sim = Simulator(textbook("manual"))
    with pytest.raises(KeyError, match="no bus 99"):
        sim.add(BusFault(99, 1.0, 1.1))
    with pytest.raises(ValueError, match="t_off"):
        sim.add(BusFault(8, 1.0, 0.9))
    with pytest.raises(KeyError, match="no branch"):
        sim.add(BranchTrip("nope", 1.0))


def test_results_save_parquet_and_csv(textbook, tmp_path):
    s = textbook("st1a-pss")
    sim = Simulator(s)
    sim.add(BusFault(8, 0.1, 0.2))
    res = sim.run(0.5)
    for name in ("r.parquet", "r.csv"):
        path = res.save(tmp_path / name)
        df = pd.read_parquet(path) if name.endswith("parquet") else pd.read_csv(path)
        assert {"t", "G1.omega", "G1.Pe", "bus8.v", "bus8.angle_deg", "L7-8a.p_mw", "G1.pss.vss"} <= set(df.columns)
        assert len(df) == len(res)
    assert not list(tmp_path.glob(".*tmp"))
    with pytest.raises(ValueError, match="parquet or .csv"):
        res.save(tmp_path / "r.xlsx")


def test_disturbance_end_of_each_event_type():
    assert BusFault(8, 1.0, 1.1).end == 1.1 and BusFault(8, 1.0).end == 1.0      # permanent: from its start
    assert BranchTrip("L7-8a", 1.0, 1.5).end == 1.5 and BranchTrip("L7-8a", 1.0).end == 1.0
    assert InputPulse("G1.exc.vref", 0.1, 1.0, 0.2).end == pytest.approx(1.2)
    assert InputStep("G1.exc.vref", 0.1, 2.0).end == 2.0
    assert InputSeries("WF.wind", [1.0, 3.0, 4.5], [12, 9, 12]).end == 4.5
    assert ParameterChange("G1.exc", "KA", 100.0, 2.5).end == 2.5
    assert disturbance_end([BusFault(8, 1.0, 1.1), BranchTrip("L7-8a", 1.1, 1.6)]) == 1.6
    assert disturbance_end([]) == 1.0


def test_a_bus_left_with_nothing_connected_is_named_when_the_network_goes_singular(textbook):
    sim = Simulator(textbook("st1a-pss"))
    sim.add(BranchTrip("L5-6", 1.0), BranchTrip("T1", 1.0))      # bus 5 keeps no branch
    with pytest.raises(SimulationDiverged, match=r"bus\(es\) 5 cut off from every synchronous machine"):
        sim.run(2.0)


def test_recorded_times_are_the_grid_points_not_a_running_sum(textbook):
    """1000 steps of 5 ms summed reach 5 - 8e-14 s; the record holds 5.0, so results index by their times."""
    sim = Simulator(textbook("st1a-pss"), step=0.005)
    sim.add(BusFault(bus=8, t_on=1.0023, t_off=1.1))          # off the grid, then back on it
    r = sim.run(10.0)
    on_grid = r.t[(r.t < 1.0023) | (r.t >= 1.1)]
    assert np.array_equal(on_grid, np.round(on_grid * 200) / 200)
    assert r.to_pandas().loc[5.0].shape == (len(r.columns()),)
    off = r.t[(r.t > 1.0023) & (r.t < 1.1)]
    assert np.allclose(off - 1.0023, np.round((off - 1.0023) / 0.005) * 0.005, atol=1e-12)   # steps from the event


def test_an_end_just_past_a_grid_point_is_reached_not_snapped_back_forever():
    """A step cut to end on t_end (or an event time) ends there: snapping it back to the grid point 2e-9 s
    before made the integrator repeat that step forever (run in a child process: a hang fails, not blocks)."""
    import subprocess
    import sys
    code = """
import numpy as np
from wadc.case.loader import load_case
from wadc.sim.events import BusFault, InputStep
from wadc.sim.simulator import Simulator
from wadc.sim.system import build_system
s = build_system(load_case('kundur-textbook', variant='st1a-pss'))
for record in (False, True):
    sim = Simulator(s, step=0.005, record=record)
    sim.advance(0.1 + 2e-9)
    assert sim.t == 0.1 + 2e-9, sim.t
sim = Simulator(s, step=0.005)
sim.add(BusFault(bus=8, t_on=0.1 + 3e-9, t_off=0.2), InputStep('G1.tm', 0.01, np.float32(0.25), True))
r = sim.run(0.3)
assert r.t[-1] == 0.3 and len(r) < 80, len(r)
print('ok')
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "ok" in done.stdout, done.stderr[-2000:]
