"""Simulator behaviour: events at exact times, stepping, divergence, results files."""

import math

import numpy as np
import pandas as pd
import pytest

from wadc.errors import SimulationDiverged
from wadc.sim.events import BranchTrip, BusFault, InputPulse, InputStep, ParameterChange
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
    with pytest.raises(KeyError, match="unknown variable"):
        sim.get("G9.omega")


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
