"""IEEEX1: the regulator limits move with the terminal voltage (VR within [VRMIN Vt, VRMAX Vt])."""

import numpy as np

from wadc.case.loader import load_case
from wadc.sim.events import InputStep
from wadc.sim.simulator import Simulator
from wadc.sim.system import build_system


def test_regulator_output_rides_the_voltage_scaled_limit():
    s = build_system(load_case("ieee39"))
    sim = Simulator(s)
    # +2 pu on the reference: KA * error far above VRMAX * Vt, so VR must sit on the moving upper limit
    sim.add(InputStep("GENROU_1.exc.vref", 2.0, 1.0, relative=True))
    res = sim.run(3.0)
    ex = s.case.generator[0].exciter
    vr, vt, vll = res["GENROU_1.exc.vr"], res["GENROU_1.exc.vt"], res["GENROU_1.exc.vll"]
    # where the regulator asks for more than VRMAX Vt (well beyond its lag), VR must sit on that moving
    # limit, which lags Vt by one step: allow the change of VRMAX Vt over one step
    lag = ex["VRMAX"] * np.abs(np.diff(vt)).max() + 1e-6
    assert np.all(vr <= ex["VRMAX"] * vt + lag)
    reached = np.maximum.accumulate(np.abs(vr - ex["VRMAX"] * vt) <= lag)   # after VR's lag TA brought it up
    pinned = (ex["KA"] * vll > ex["VRMAX"] * vt + 0.5) & reached
    assert pinned.sum() > 20 and vt[pinned].max() > 1.02        # held at a limit other than the fixed VRMAX
    assert np.all(np.abs(vr[pinned] - ex["VRMAX"] * vt[pinned]) <= lag)


def test_constant_limits_when_asked():
    """VT_LIMITS = 0 (what ANDES 2.0 integrates, as the importer maps it): VR sits on VRMAX itself while
    Vt moves, and the non-windup clamp takes the constant limit (no scale slot)."""
    import pytest

    from wadc.errors import CaseError
    case = load_case("ieee39")
    case.generator[0].exciter["VT_LIMITS"] = 0.0
    s = build_system(case)
    inst = s.by_name["GENROU_1.exc"]
    rows = s.clamps[0][:, 0].tolist()
    assert s.clamps[0][rows.index(inst.state("vr")), 1] == -1
    sim = Simulator(s)
    sim.add(InputStep("GENROU_1.exc.vref", 2.0, 1.0, relative=True))
    res = sim.run(3.0)
    ex = case.generator[0].exciter
    vr, vt = res["GENROU_1.exc.vr"], res["GENROU_1.exc.vt"]
    on = np.abs(vr - ex["VRMAX"]) < 1e-9
    assert on.sum() > 20 and np.abs(vt[on] - 1.0).max() > 0.02 and vr.max() <= ex["VRMAX"] + 1e-9
    case.generator[0].exciter["VT_LIMITS"] = 0.5
    with pytest.raises(CaseError, match="field 'VT_LIMITS': must be one of"):
        build_system(case)
