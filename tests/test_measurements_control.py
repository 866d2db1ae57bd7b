"""PMU layer, supervisor and the conventional (residue-designed) wide-area damper (issue 4)."""


import numpy as np
import pytest

from wadc.analysis.linear import linearize
from wadc.case.loader import load_case
from wadc.control.loop import NoWideArea, Supervisor, run_closed_loop
from wadc.control.pod import ConventionalWAC, _closed_loop_mode, design_pod
from wadc.measurements.pmu import PMUConfig, PMUStream, wide_area_measurements
from wadc.sim.events import InputStep
from wadc.sim.scenario import add_scenario
from wadc.sim.simulator import Simulator
from wadc.sim.system import build_system


@pytest.fixture(scope="module")
def wind():
    return build_system(load_case("kundur-wind"))


def _drive(stream, signal, t_end):
    """Feed a stream with frames of signal(t) at its rate; return (t, newest received value, its timestamp)."""
    out = []
    period = stream.config.period
    for k in range(int(round(t_end / period)) + 1):
        t = k * period
        stream.measure(t, lambda name: signal(t))
        fr = stream.receive(t)
        out.append((t, np.nan if fr is None else fr.values[0], np.nan if fr is None else fr.timestamp))
    return np.array(out)


def test_delayed_step_arrives_one_latency_later():
    stream = PMUStream(["y"], PMUConfig(rate=60.0, latency=0.05))
    rec = _drive(stream, lambda t: 1.0 if t >= 0.5 - 1e-9 else 0.0, 1.0)
    first = rec[np.argmax(rec[:, 1] == 1.0)]
    assert first[0] == pytest.approx(0.55, abs=1e-9)      # measured at 0.5, seen at 0.5 + latency
    assert first[2] == pytest.approx(0.5, abs=1e-9)


def test_reporting_rate_and_jitter_bounds():
    stream = PMUStream(["y"], PMUConfig(rate=30.0, latency=0.02, jitter=0.01, seed=3))
    rec = _drive(stream, lambda t: t, 2.0)
    stamps = np.unique(rec[~np.isnan(rec[:, 2]), 2])
    assert np.allclose(stamps * 30, np.round(stamps * 30))     # frames only at reporting instants
    age = rec[:, 0] - rec[:, 2]
    assert np.nanmin(age) >= 0.02 - 1e-9


def test_jitter_spreads_the_delays_as_a_half_normal():
    """Delay = latency + |N(0, jitter)|: mean latency + jitter sqrt(2/pi), spread jitter sqrt(1 - 2/pi)."""
    stream = PMUStream(["y"], PMUConfig(rate=60.0, latency=0.05, jitter=0.02, seed=7))
    delays = []
    for k in range(2000):
        stream.measure(k / 60, lambda c: 0.0)
        delays.append(stream.in_flight[-1].arrival - stream.in_flight[-1].timestamp)
        stream.in_flight.clear()
    delays = np.array(delays)
    assert delays.min() >= 0.05 - 1e-12
    assert np.mean(delays) == pytest.approx(0.05 + 0.02 * np.sqrt(2 / np.pi), rel=0.03)
    assert np.std(delays) == pytest.approx(0.02 * np.sqrt(1 - 2 / np.pi), rel=0.1)


def test_lost_frames_are_not_replaced_by_fresh_data():
    stream = PMUStream(["y"], PMUConfig(rate=60.0, latency=0.0, loss=0.3, seed=1))
    rec = _drive(stream, lambda t: t, 5.0)
    assert 0.2 < stream.lost / stream.sent < 0.4
    held = rec[:, 2] < rec[:, 0] - 1e-9            # instants where the newest frame is older than now
    assert held.sum() == pytest.approx(stream.lost, abs=2)
    assert np.allclose(rec[:, 1], rec[:, 2])         # the value is always the one measured at its timestamp


def test_noise_is_seeded_and_has_the_configured_size():
    a = PMUStream(["y"], PMUConfig(latency=0.0, noise=0.01, seed=7))
    b = PMUStream(["y"], PMUConfig(latency=0.0, noise=0.01, seed=7))
    ra, rb = _drive(a, lambda t: 0.0, 20.0), _drive(b, lambda t: 0.0, 20.0)
    assert np.array_equal(ra[:, 1], rb[:, 1])
    assert np.std(ra[:, 1]) == pytest.approx(0.01, rel=0.1)


def test_bad_pmu_config():
    with pytest.raises(ValueError, match="loss"):
        PMUConfig(loss=1.5)
    with pytest.raises(ValueError, match="rate"):
        PMUConfig(rate=0)


def test_wide_area_state_is_coi_referenced(wind):
    meas = wide_area_measurements(wind, PMUConfig(latency=0.0))
    sim = Simulator(wind)
    sim.add(InputStep("G1.gov.pref", 0.05, 0.0, relative=True))
    sim.advance(1.0)
    meas.measure(sim.t, sim.get)
    st = meas.state(sim.t)
    assert st.x_G.shape == (4,) and st.x_w.shape == (2,)
    assert abs(np.dot(meas.M, st.x_G)) / meas.M.sum() < 1e-14   # COI reference (eq. 7)
    assert st.x_G[0] > 0                                  # G1 accelerated by its reference step


class _Bad:
    def __init__(self, value):
        self.channels = ["G1.exc.vaux", "WF.dp_wac"]
        self.value = value

    def reset(self):
        pass

    def act(self, state):
        return np.array([self.value, 0.01])


@pytest.mark.parametrize("value,reason", [(np.nan, "non-finite"), (1e6, "out-of-range")])
def test_supervisor_keeps_bad_outputs_from_the_plant(wind, value, reason):
    sim = Simulator(wind)
    sup = Supervisor()
    log = run_closed_loop(sim, _Bad(value), 0.5, pmu=PMUConfig(latency=0.0), supervisor=sup)
    assert np.all(log.u_applied == 0.0)
    assert sim.get("G1.exc.vaux") == 0.0 and sim.get("WF.dp_wac") == 0.0
    assert any(reason in r for _, r in sup.log)


def test_supervisor_clips_and_falls_back_on_stale_data(wind):
    sim = Simulator(wind)
    sup = Supervisor(limit=0.1, stale_after=0.1)
    log = run_closed_loop(sim, _Bad(0.5), 2.0, pmu=PMUConfig(latency=0.0, loss=0.9, seed=2), supervisor=sup)
    fresh = log.u_applied[:, 0] != 0
    assert np.all(np.abs(log.u_applied) <= 0.1 + 1e-12)
    assert fresh.any() and (~fresh).any()
    assert any("stale" in r for _, r in sup.log)


def test_residue_design_reaches_target_damping(wind):
    d = design_pod(wind, actuator="WF.dp_wac", target_damping=0.25)
    lm = linearize(wind, inputs=["WF.dp_wac"], outputs=["G1.omega - G3.omega"])
    m = _closed_loop_mode(lm, d, d.K, d.mode_closed)
    assert -m.real / abs(m) == pytest.approx(0.25, abs=1e-3)
    assert d.damping_open < 0.2
    text = d.describe()
    assert "residue" in text and "T1" in text and "K =" in text


def test_conventional_wac_damps_the_fault_ringdown(wind):
    case = wind.case
    d = design_pod(wind, actuator="WF.dp_wac", target_damping=0.25)
    iae = {}
    for name, ctrl in (("pss", NoWideArea()), ("conv", ConventionalWAC(d, 1 / 60))):
        sim = Simulator(wind, step=1 / 240)
        add_scenario(sim, case, "case2-fault")
        run_closed_loop(sim, ctrl, 10.0, pmu=PMUConfig(latency=0.02))
        res = sim.results()
        keep = res.t > 2.0
        iae[name] = np.trapezoid(np.abs(res["G1.omega"] - res["G3.omega"])[keep], res.t[keep])
    assert iae["conv"] < 0.9 * iae["pss"]


def test_declared_extra_channels_reach_the_controller(wind):
    meas = wide_area_measurements(wind, PMUConfig(latency=0.0), extra=["branch:L7-8a.p", "bus7.angle"])
    sim = Simulator(wind)
    meas.measure(0.0, sim.get)
    st = meas.state(0.0)
    sf, _ = wind.branches.flows(wind.pf.V)
    assert st.raw["branch:L7-8a.p"] == pytest.approx(sf[wind.branches.index("L7-8a")].real)
    assert st.raw["bus7.angle"] == pytest.approx(np.angle(wind.pf.V[wind.bus_position(7)]))


def _case2(wind, ctrl, supervisor, t_end=15.0, latency=0.05):
    """case2-fault with a controller; returns (IAE of omega_31, peak |omega_31| over the last 2 s, log)."""
    sim = Simulator(wind, step=1 / 240)
    add_scenario(sim, wind.case, "case2-fault")
    log = run_closed_loop(sim, ctrl, t_end, pmu=PMUConfig(latency=latency), supervisor=supervisor)
    res = sim.results()
    keep = np.concatenate([[True], np.diff(res.t) > 0])
    t, w31 = res.t[keep], (res["G1.omega"] - res["G3.omega"])[keep]
    return np.trapezoid(np.abs(w31), t), np.abs(w31[t > t_end - 2.0]).max(), log


@pytest.fixture(scope="module")
def pss_alone(wind):
    return _case2(wind, NoWideArea(), Supervisor())


def test_harm_detector_ramps_a_sign_flipped_damper_out(wind, pss_alone):
    """A sign-flipped energy damper (the teacher law with K = -10) makes case 2 four times worse than PSS
    alone; the harm detector must trip, log why, and the run must stay within the stated margins of PSS alone:
    IAE at most 2.2 x PSS alone's (4.1 x without the detector). The swing over the last 2 s is at most 12 x
    PSS alone's (the WAC leaves at 3.4 s and 9.8 s with a larger swing than PSS alone had then, which PSS
    then damps) and a tenth of the swing left without the detector (220 x PSS alone's, not decaying)."""
    from wadc.control.acd import TeacherLaw
    from wadc.control.loop import HarmDetector
    flipped = TeacherLaw(K_G=-10.0, K_P=-10.0, K_Q=-0.02)
    iae_pss, end_pss, _ = pss_alone
    iae_off, end_off, _ = _case2(wind, flipped, Supervisor(stale_after=1.0, harm=None))
    sup = Supervisor(stale_after=1.0, harm=HarmDetector())
    iae_on, end_on, log = _case2(wind, flipped, sup)
    assert iae_off > 3.0 * iae_pss                       # the controller is harmful
    trips = [(t, r) for t, r in log.fallbacks if "harm detector: oscillation energy" in r]
    assert trips and trips[0][0] < 4.0
    assert iae_on < 2.2 * iae_pss and iae_on < 0.6 * iae_off
    assert end_on < 0.1 * end_off and end_on < 12 * end_pss      # decaying under PSS alone at the end


def test_harm_detector_leaves_a_good_damper_alone_and_readmits(wind, pss_alone):
    from wadc.control.acd import TeacherLaw
    from wadc.control.loop import HarmDetector
    iae, _, log = _case2(wind, TeacherLaw(), Supervisor(stale_after=1.0, harm=HarmDetector()))
    assert not log.fallbacks and iae < 0.7 * pss_alone[0]
    # a damper that harms only for a while (sign flipped until 4 s) is ramped out, then admitted again
    class Temporary(TeacherLaw):
        def act(self, state):
            return self.law(state.x_G, state.x_w) * (-1.5 if state.t < 4.0 else 1.0)
    sup = Supervisor(stale_after=1.0, harm=HarmDetector(hold=2.0))
    _, _, log = _case2(wind, Temporary(), sup)
    reasons = [r for _, r in log.fallbacks]
    assert any("ramping the WAC out" in r for r in reasons) and "re-admitting" in reasons[-1]
    assert sup.harm.admitted and sup.harm.scale == 1.0


def test_supervisor_settings_are_checked():
    from wadc.control.loop import HarmDetector
    with pytest.raises(ValueError, match="stale_after"):
        Supervisor(stale_after=-1.0)
    with pytest.raises(ValueError, match="growth"):
        HarmDetector(growth=0.2)


def test_harm_detector_catches_a_damper_merely_worse_than_local_control(wind, pss_alone):
    """A weak, wrong-signed damper (the teacher law at K = -3) never makes the oscillation grow: the growth
    bound alone does not see it, although it is 1.3 x PSS alone's IAE. Against the decay local control alone
    gives (2 sigma of PSS alone's inter-area mode on the linear plant, 1.08/s), its swing decays at about
    0.77/s and the detector ramps it out; the good teacher law (decaying at 1.5-2.5/s) is left alone."""
    from wadc.control.acd import TeacherLaw
    from wadc.control.certify import latency_schedule
    from wadc.control.loop import HarmDetector
    from wadc.control.pod import linearize_wide_area
    local = latency_schedule(TeacherLaw(), linearize_wide_area(wind), 1 / 60, delays=[]).local_decay
    assert 1.0 < local < 1.2
    weak = TeacherLaw(K_G=-3.0, K_P=-3.0, K_Q=-0.006)
    iae_pss, end_pss, _ = pss_alone
    iae_old, end_old, log_old = _case2(wind, weak, Supervisor(stale_after=1.0, harm=HarmDetector()))
    assert iae_old > 1.2 * iae_pss and not log_old.fallbacks            # worse than PSS, never "growing"
    iae_new, end_new, log = _case2(wind, weak, Supervisor(stale_after=1.0, harm=HarmDetector(local_decay=local)))
    trips = [(t, r) for t, r in log.fallbacks if "slower than 0.8 x" in r]
    assert trips and trips[0][0] < 5.0
    assert iae_new < 0.97 * iae_old and end_new < 0.75 * end_old
    iae_good, _, log_good = _case2(wind, TeacherLaw(), Supervisor(stale_after=1.0,
                                                                 harm=HarmDetector(local_decay=local)))
    assert not log_good.fallbacks and iae_good < 0.7 * iae_pss


class _Schedule:
    """A latency schedule with a known answer: full gain below 0.2 s, half below 0.4 s, none beyond."""

    local_decay = 1.0

    def alpha(self, age):
        return 1.0 if age < 0.2 else (0.5 if age < 0.4 else 0.0)

    def certified_range(self):
        return 0.35


def test_supervisor_schedules_the_gain_on_the_median_frame_age():
    from wadc.measurements.pmu import WideAreaState
    T = 1 / 60
    sup = Supervisor(stale_after=1.0, harm=None, schedule=_Schedule(), age_window=0.5, ramp=0.5)
    sup.reset()

    def out(k, age):
        t = k * T
        return sup.filter(t, ["a"], np.array([0.05]), WideAreaState(t, t - age, np.zeros(2), np.zeros(0), {}))[0]
    u = [out(k, 0.1) for k in range(60)]
    assert u == [0.05] * 60 and not sup.log
    u = [out(k, 0.6 if k % 10 == 0 else 0.1) for k in range(60, 120)]   # every tenth frame late: the median holds
    assert u == [0.05] * 60 and not sup.log
    u = np.array([out(k, 0.5) for k in range(120, 240)])               # the link slows down to 0.5 s
    assert np.all(np.diff(u) <= 1e-15) and u[-1] == 0.0
    assert np.max(-np.diff(u)) <= 0.05 * T / 0.5 + 1e-12               # ramped, never a jump
    k0 = int(np.argmax(u < 0.05))
    assert k0 * T <= 0.5 / 2 + 2 * T                                   # the median moves after half the window
    assert any("frame age 0.50 s beyond the 0.35 s this controller is certified for; local control only" in r
               for _, r in sup.log)
    u = [out(k, 0.3) for k in range(240, 330)]
    assert u[-1] == pytest.approx(0.025) and "wide-area gain x0.50" in sup.log[-1][1]
    with pytest.raises(ValueError, match="schedule"):
        Supervisor(schedule=object())
    with pytest.raises(ValueError, match="age_window"):
        Supervisor(age_window=0.0)
