"""Latency certification (control/certify.py): the delayed closed loop, the controllers' linear
realisations against their runtime code, and the schedule on kundur-wind's linear plant."""

import math

import numpy as np
import pytest

from wadc.analysis.linear import electromechanical_modes, modes_of
from wadc.case.loader import load_case
from wadc.control.acd import ACDConfig, AdaptiveCriticWAC, TeacherLaw
from wadc.control.certify import (ZETA_GAIN, ZETA_MIN, LinearController, PlantModel, closed_loop, latency_schedule,
                                  realise)
from wadc.control.lqr import LQGController, design_lqg
from wadc.control.pod import ConventionalWAC, MultiChannelWAC, design_multichannel_pod, design_pod, \
    linearize_wide_area
from wadc.measurements.pmu import PMUConfig, WideAreaState
from wadc.sim.system import build_system

T = 1 / 60


@pytest.fixture(scope="module")
def system():
    return build_system(load_case("kundur-wind"))


@pytest.fixture(scope="module")
def wa(system):
    return linearize_wide_area(system)


def _scalar_plant(a, b):
    return PlantModel(np.array([[a]]), np.array([[b]]), np.array([[1.0]]), 1, 0, np.zeros(0), T, ["u"],
                      np.array([True]))


@pytest.mark.parametrize("delay", [0, 1, 3, 7])
def test_delayed_loop_has_the_characteristic_roots(delay):
    """x+ = a x + b alpha u, u = -K y_{k-d}: z^(d+1) - a z^d + alpha b K = 0."""
    a, b, K, alpha = 0.97, 0.5, 0.8, 0.6
    lc = LinearController([np.zeros((0, 0))], [np.zeros((0, 1))], [np.zeros((1, 0))], [np.array([[-K]])], "gain")
    z = np.linalg.eigvals(closed_loop(_scalar_plant(a, b), lc, delay, alpha))
    z = np.sort_complex(z[np.abs(z) > 1e-9])
    poly = np.zeros(delay + 2)
    poly[0], poly[1], poly[-1] = 1.0, -a, alpha * b * K
    if delay == 0:
        poly = np.array([1.0, -a + alpha * b * K])
    np.testing.assert_allclose(z, np.sort_complex(np.roots(poly)), atol=1e-9)


def test_held_decisions_are_the_lifted_loop():
    """A controller deciding every 2 frames (hold in between) on a scalar plant: the two-frame map is
    x(k+2) = a^2 x + (a + 1) b alpha u_k with u_k = -K x_k."""
    a, b, K, alpha = 0.9, 0.4, 1.5, 1.0
    # state: the held output; phase 0 decides, phase 1 holds
    lc = LinearController([np.zeros((1, 1)), np.eye(1)], [np.array([[-K]]), np.zeros((1, 1))],
                          [np.zeros((1, 1)), np.eye(1)], [np.array([[-K]]), np.zeros((1, 1))], "held")
    z = np.linalg.eigvals(closed_loop(_scalar_plant(a, b), lc, 0, alpha))
    z = z[np.abs(z) > 1e-12]
    assert z.size == 1 and abs(z[0] - (a * a - (a + 1) * b * alpha * K)) < 1e-9


def _drive(ctrl, delay, n=120, amp=2e-5, seed=1, machines=("G1", "G2", "G3", "G4"), alpha=1.0):
    """Random small wide-area states with frames ``delay`` old; returns (x sequence, outputs). ``alpha``: the
    supervisor's gain, reported to a controller that remembers what was applied, as the closed loop does."""
    rng = np.random.default_rng(seed)
    X = amp * rng.standard_normal((n, 6)).cumsum(axis=0) / 3
    X[:, 5] *= 50.0                                            # Edot/E in 1/s
    ctrl.reset()
    U = []
    for k in range(n):
        raw = {f"{m}.omega": 1.0 + X[k, i] for i, m in enumerate(machines)}
        st = WideAreaState(k * T, (k - delay) * T, X[k, :4].copy(), X[k, 4:].copy(), raw)
        U.append(np.asarray(ctrl.act(st), dtype=float))
        if getattr(ctrl, "remembers_applied", False):
            ctrl.observe_applied(alpha * U[-1], U[-1])
    return X, np.array(U)


def _simulate(lc: LinearController, X):
    xc = np.zeros(lc.A[0].shape[0])
    U = []
    for k, x in enumerate(X):
        p = k % lc.period
        U.append(lc.C[p] @ xc + lc.D[p] @ x)
        xc = lc.A[p] @ xc + lc.B[p] @ x
    return np.array(U)


def _sb3():
    from wadc.control.sb3_baseline import SB3Controller
    rng = np.random.default_rng(3)
    layers = [(rng.normal(0, 0.3, (16, 12)), np.zeros(16)), (rng.normal(0, 0.3, (16, 16)), np.zeros(16))]   # at rest: 0
    head = (rng.normal(0, 0.3, (6, 16)), np.zeros(6))
    return SB3Controller(layers, head, {"activation": "tanh", "u_max": 0.1, "channels": list(AdaptiveCriticWAC().channels),
                                        "speed_scale": 0.004, "edot_scale": 0.5})


@pytest.mark.parametrize("kind,delay", [("conv-wac", 3), ("conv-wac-mc", 3), ("teacher", 0), ("teacher", 3),
                                        ("lqr", 0), ("lqr", 4), ("acd", 0), ("acd", 3), ("acd", 9),
                                        ("sb3", 0), ("sb3", 3), ("sb3", 9)])
def test_linear_realisation_acts_as_the_controller_runs(system, wa, kind, delay):
    """The realisation, run on the same small inputs, gives the runtime controller's outputs."""
    if kind == "conv-wac":
        ctrl = ConventionalWAC(design_pod(system, target_damping=0.25), T)
    elif kind == "conv-wac-mc":
        ctrl = MultiChannelWAC(design_multichannel_pod(model=wa, target_damping=0.25), T)
    elif kind == "teacher":
        ctrl = TeacherLaw()
    elif kind == "lqr":
        ctrl = LQGController(design_lqg(pmu=PMUConfig(rate=60, latency=0.05), model=wa))
    elif kind == "acd":
        ctrl = AdaptiveCriticWAC(ACDConfig(learn_online=False, seed=4))
        for net in (ctrl.action,):       # a policy far from linear at the origin would not test much
            net.W2 *= 30.0
    else:
        ctrl = _sb3()
    X, U = _drive(ctrl, delay)
    lc = realise(ctrl, wa, T, delay)
    V = _simulate(lc, X)
    scale = np.abs(U).max()
    assert scale > 1e-5
    err = np.abs(U - V).max() / scale
    # exact for the linear laws (rounding only); first order for the networks at these small inputs
    assert err < (5e-3 if kind in ("acd", "sb3") else 1e-9)
    if kind in ("acd", "sb3"):
        # and the gap is the networks' curvature, not a wrong slope: it shrinks with the inputs' size
        X4, U4 = _drive(ctrl, delay, amp=5e-6)
        err4 = np.abs(U4 - _simulate(lc, X4)).max() / np.abs(U4).max()
        assert err4 < 0.5 * err


@pytest.mark.parametrize("delay", [0, 4, 9])
def test_the_lqgs_realisation_remembers_the_scaled_signal_it_is_told_was_applied(wa, delay):
    """At a supervisor gain below 1 the LQG's prediction over the delay runs on what the plant got (it is told
    through observe_applied); the certification's realisation at that gain does the same, exactly, and differs
    from the unscaled one (so the gain matters to it), at zero delay too (the filter's time update from the
    last frame runs on the last applied input)."""
    ctrl = LQGController(design_lqg(pmu=PMUConfig(rate=60, latency=0.05), model=wa))
    X, U = _drive(ctrl, delay, alpha=0.6)
    scale = np.abs(U).max()
    assert np.abs(U - _simulate(realise(ctrl, wa, T, delay, alpha=0.6), X)).max() / scale < 1e-9
    gap = np.abs(U - _simulate(realise(ctrl, wa, T, delay), X)).max() / scale
    assert gap > 1e-3
    k = ctrl.k
    ctrl.observe_applied(np.full(6, 0.01), None)          # no decision this frame: the memory is left alone
    assert not np.allclose(ctrl.u_hist[k], 0.01)
    ctrl.observe_applied(np.full(6, 0.01), U[-1])
    assert np.allclose(ctrl.u_hist[k], 0.01)


def test_local_reference_is_the_plants_own_inter_area_mode(wa):
    sched = latency_schedule(TeacherLaw(), wa, T, delays=[])
    cont = min(electromechanical_modes(modes_of(wa.lm.A, wa.lm.states), fmin=0.2, fmax=1.0),
               key=lambda m: m.frequency_hz)
    z = -cont.eigenvalue.real / abs(cont.eigenvalue)
    assert sched.local.zeta_inter_area == pytest.approx(z, abs=1e-6)
    assert sched.local_decay == pytest.approx(-2 * cont.eigenvalue.real, rel=1e-6)


def test_schedule_admits_at_low_latency_and_falls_back_at_500_ms(system, wa):
    """The residue damper is certified at full gain at 50 ms and not at 500 ms; a sign-flipped energy damper
    is never certified; where a gain is certified, its loop meets the criteria."""
    conv = latency_schedule(ConventionalWAC(design_pod(system, target_damping=0.25), T), wa, T, "conv-wac",
                            delays=[0, 3, 30])
    assert conv.certify(3).alpha == 1.0 and conv.certify(30).alpha == 0.0
    assert 0.0 <= conv.certified_range() < 0.5
    m = conv.certify(3).modes
    assert m.zeta_inter_area >= max(ZETA_MIN, conv.local.zeta_inter_area + ZETA_GAIN)
    assert m.zeta_rotor >= conv.local.zeta_rotor - 1e-4 and m.radius < 1
    flipped = latency_schedule(TeacherLaw(K_G=-10.0, K_P=-10.0, K_Q=-0.02), wa, T, delays=[0, 3])
    assert flipped.certify(0).alpha == 0.0 and flipped.certify(3).alpha == 0.0
    assert "inter-area zeta" in flipped.certify(0).reason
    assert flipped.certified_range() == -1.0


def test_shipped_schedule_interpolates_conservatively(system, wa):
    import pickle
    sched = latency_schedule(TeacherLaw(), wa, T, delays=[3, 9])
    shipped = pickle.loads(pickle.dumps(sched))
    assert shipped.controller is None
    a3, a9 = sched.certify(3).alpha, sched.certify(9).alpha
    assert shipped.alpha(6 * T) == min(a3, a9)
    # conservative, not only the smaller neighbour: the certified gains at a delay are a prefix of ALPHAS
    # (every smaller gain passes), so a shipped gain at or below the certificate's is itself certified there
    for d in range(4, 9):
        assert shipped.alpha(d * T) <= sched.certify(d).alpha + 1e-12, d
    assert shipped.alpha(20 * T) == 0.0                 # beyond what was certified: local control
    assert math.isclose(shipped.alpha(3 * T), a3)


def test_the_supervisors_lookup_of_a_made_certificate_does_not_limit_threads(wa, monkeypatch):
    """The supervisor asks the schedule every frame; a certificate already made (or, shipped to a worker, the
    smaller of its neighbours') is looked up without entering threadpoolctl's limit, which reads the process's
    libraries each time (3 ms a frame: the suite's runs took 20x longer); a new certification still enters it."""
    import pickle
    import wadc.analysis.linear as linear
    sched = latency_schedule(TeacherLaw(), wa, T, delays=[3, 9])
    entered = []
    real = linear.threadpool_limits

    def counting(*args, **kwargs):
        entered.append(args)
        return real(*args, **kwargs)
    monkeypatch.setattr(linear, "threadpool_limits", counting)
    shipped = pickle.loads(pickle.dumps(sched))
    for k in range(50):
        sched.alpha(3 * T)
        shipped.alpha((3 + k % 6) * T)
    assert entered == []
    sched.certify(5)
    assert len(entered) == 1 and 5 in sched.certificates


def test_teacher_on_area_signals_leaves_the_local_modes_to_the_pss(wa):
    """The teacher law on area signals: a swing of the machines of one area against each other (a local mode)
    gives no exciter signal, an inter-area swing the area's speed; through 150 ms of latency that law keeps
    the local modes' damping and is certified at a higher gain than the same law on each machine's own
    speed (on kundur-wind: x1 against x0.55), with more inter-area damping."""
    own, area = TeacherLaw(), TeacherLaw(areas=True)
    local = np.array([1e-3, -1e-3, 2e-3, -2e-3])          # G1 vs G2, G3 vs G4 (equal inertias within an area)
    assert np.abs(area.law(local, np.zeros(2))[:4]).max() < 1e-15
    assert np.abs(own.law(local, np.zeros(2))[:4]).max() > 5e-3
    inter = np.array([1e-3, 1e-3, -1e-3, -1e-3])
    assert np.allclose(area.law(inter, np.zeros(2))[:4], 10.0 * inter)
    c_own = latency_schedule(own, wa, T, delays=[9]).certify(9)
    c_area = latency_schedule(area, wa, T, delays=[9]).certify(9)
    assert c_area.alpha > c_own.alpha + 0.2, (c_own, c_area)
    assert c_area.modes.zeta_inter_area > c_own.modes.zeta_inter_area + 0.01
    assert c_area.modes.zeta_rotor >= c_area.modes.zeta_inter_area - 1e-9    # the local modes are not the limit


def test_teacher_local_age_feeds_back_own_speeds_only_for_fresh_frames(wa):
    """``TeacherLaw.local_age`` (``ACDConfig.teacher_local_age``): own speeds up to that age, area signals from
    twice it, linear in between; the certification linearises the law at the age the delay gives."""
    own, blend = TeacherLaw(), TeacherLaw(areas=True, local_age=0.1)
    local, z = np.array([1e-3, -1e-3, 2e-3, -2e-3]), np.zeros(2)
    np.testing.assert_allclose(blend.law(local, z, 0.05), own.law(local, z), rtol=0, atol=1e-15)
    np.testing.assert_allclose(blend.law(local, z, 0.15), 0.5 * own.law(local, z), rtol=0, atol=1e-15)
    assert np.abs(blend.law(local, z, 0.2)).max() < 1e-15 and np.abs(blend.law(local, z)).max() < 1e-15
    np.testing.assert_allclose(realise(blend, wa, T, 3).D[0], realise(own, wa, T, 3).D[0], atol=1e-9)
    np.testing.assert_allclose(realise(blend, wa, T, 12).D[0], realise(TeacherLaw(areas=True), wa, T, 12).D[0],
                               atol=1e-9)


def test_teacher_on_area_signals_needs_two_areas():
    from wadc.control.acd import ACDSpec
    spec = ACDSpec(("G1", "G2"), (10.0, 10.0), (), ("G1.exc.vaux", "G2.exc.vaux"), (1, 1))
    with pytest.raises(ValueError, match="at least two control areas"):
        TeacherLaw(spec=spec, areas=True, wind=False)
    assert TeacherLaw(spec=spec, wind=False).law(np.array([1e-3, -1e-3]), np.zeros(0)).any()
