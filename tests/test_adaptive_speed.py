"""The opt-in adaptive step (``Simulator(max_step=...)``): as accurate as the fixed default step against a
fine reference, with far fewer steps; exact event and frame times; and the Newton rule that keeps the
iteration matrix (``dae.THETA_KEEP``) measured by its rebuild count."""

import numpy as np
import pytest

from wadc.case.loader import load_case
from wadc.sim import dae
from wadc.sim.events import BusFault
from wadc.sim.simulator import Simulator
from wadc.sim.system import build_system


@pytest.fixture(scope="module")
def kundur():
    return build_system(load_case("kundur-textbook", variant="st1a-pss+governors"))


def _run(system, step, t_end=10.0, **kw):
    sim = Simulator(system, step=step, **kw)
    sim.add(BusFault(8, 1.0, 1.1, 0.0, 1e-4))
    return sim, sim.run(t_end)


def _speed_error(system, res, ref):
    """max |omega - omega_ref| over the machines / the reference's peak speed deviation (on its grid)."""
    gens = [n[:-len(".omega")] for n in system.state_names if n.endswith(".omega")]
    k = np.r_[np.diff(res.t) > 0, True]          # an event's point is recorded twice: keep the later one
    kr = np.r_[np.diff(ref.t) > 0, True]
    om = np.column_stack([np.interp(ref.t[kr], res.t[k], res[f"{g}.omega"][k]) for g in gens])
    omr = np.column_stack([ref[f"{g}.omega"][kr] for g in gens])
    return float(np.abs(om - omr).max() / np.abs(omr - 1.0).max())


def test_adaptive_step_keeps_the_default_steps_accuracy_with_fewer_steps(kundur):
    _, ref = _run(kundur, 0.001)                                  # the known answer: a 1 ms run
    fixed, res_fixed = _run(kundur, 0.005)
    coarse, res_coarse = _run(kundur, 0.04)
    adapt, res_adapt = _run(kundur, 0.005, max_step=0.08)
    e_fixed, e_coarse, e_adapt = (_speed_error(kundur, r, ref) for r in (res_fixed, res_coarse, res_adapt))
    # measured: 0.24 % (5 ms), 2.5 % (40 ms), 0.24 % adaptive with 336 steps instead of 2,000
    assert e_adapt < 1.5 * e_fixed < 0.2 * e_coarse
    assert adapt.stats["steps"] < 0.3 * fixed.stats["steps"]
    dt = np.diff(res_adapt.t)
    assert dt.max() > 0.039                                       # it did grow in the quiet stretch
    # the fault and its clearing land on their times, and the step starts again from 5 ms at each event
    for t_ev in (1.0, 1.1):
        at = np.flatnonzero(np.isclose(res_adapt.t, t_ev, atol=1e-12, rtol=0))
        assert at.size == 2                                       # recorded before and after the event
        assert res_adapt.t[at[-1] + 1] - t_ev == pytest.approx(0.005, abs=1e-12)
    on_fault = (res_adapt.t[:-1] >= 1.0) & (res_adapt.t[1:] <= 1.1)
    assert np.allclose(dt[on_fault & (dt > 0)], 0.005, atol=1e-12)


def test_stepped_interface_keeps_its_frame_times_with_an_adaptive_step(kundur):
    sim = Simulator(kundur, step=0.005, max_step=0.08)
    sim.add(BusFault(8, 1.0, 1.1, 0.0, 1e-4))
    frames = np.round(np.arange(1, 251) * 0.02, 12)
    for t in frames:
        sim.advance(t)
        assert sim.t == t
        sim.set("G1.exc.vaux", 0.0)
    res = sim.results()
    assert np.isin(frames, res.t).all()
    _, cont = _run(kundur, 0.005, t_end=5.0, max_step=0.08)
    # frames cap the step at 20 ms; both runs control the same local error
    assert _speed_error(kundur, res, cont) < 0.01


def test_without_the_error_control_the_step_would_grow_into_a_worse_trajectory(kundur):
    _, ref = _run(kundur, 0.001)
    tight, res_tight = _run(kundur, 0.005, max_step=0.08, step_tol=1e-5)
    loose, res_loose = _run(kundur, 0.005, max_step=0.08, step_tol=1.0)
    # a tolerance that never binds doubles the step up to max_step regardless of what happens
    assert loose.stats["steps"] < tight.stats["steps"]
    assert _speed_error(kundur, res_loose, ref) > 2 * _speed_error(kundur, res_tight, ref)


@pytest.mark.parametrize("kw, match", [({"max_step": 0.001}, "max_step"), ({"max_step": float("nan")}, "max_step"),
                                       ({"max_step": 0.08, "step_tol": 0.0}, "step_tol")])
def test_bad_adaptive_settings_are_refused(kundur, kw, match):
    with pytest.raises(ValueError, match=match):
        Simulator(kundur, step=0.005, **kw)


def test_theta_keep_trades_rebuilds_against_iterations_at_a_long_step():
    """At ANDES's 1/30 s step a step after the fault takes about three Newton iterations; one that needed more
    than two rebuilds the iteration matrix only if Newton contracted slower than ``dae.THETA_KEEP``. Measured
    (kundur-textbook + npcc, 10 s, bus fault), rebuilds / iterations: 10 / 1,542 at 0.3 (the setting), 19 /
    1,451 at 0 (rebuild after every such step), 8 / 1,857 at 0.9 (the matrix kept while Newton crawls)."""
    assert 0.0 < dae.THETA_KEEP < 0.5          # the rate test itself accepts only below 0.5
    jac = it = 0
    for case, variant, bus in (("kundur-textbook", "st1a-pss+governors", 8), ("npcc", None, 105)):
        sim = Simulator(build_system(load_case(case, variant=variant)), step=1 / 30)
        sim.add(BusFault(bus, 1.0, 1.1, 0.0, 1e-4))
        sim.run(10.0)
        assert sim.stats["relaxed_steps"] == 0
        jac += sim.stats["jacobians"]
        it += sim.stats["iterations"]
    assert jac <= 14 and it <= 1700
