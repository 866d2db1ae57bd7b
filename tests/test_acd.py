"""The adaptive-critic controller: objective, gradients, delay taps, weights files, training (issues 4 and 8)."""

import copy
import math

import numpy as np
import pytest

from wadc.case.loader import load_case
from wadc.control.acd import MLP, ACDConfig, ACDSpec, AdaptiveCriticWAC, AlignedIdentifier, _decide, centred_policy
from wadc.control.training import EpisodeResult, SystemCache, sample_disturbances, serial_map, train
from wadc.errors import WeightsError
from wadc.measurements.pmu import WideAreaState


def _fd(f, x, eps=1e-6):
    g = np.zeros_like(x)
    for i in range(x.size):
        xp, xm = x.copy(), x.copy()
        xp.flat[i] += eps
        xm.flat[i] -= eps
        g.flat[i] = (f(xp) - f(xm)) / (2 * eps)
    return g


@pytest.mark.parametrize("shape", [(55, 35, 6), (49, 25, 1)])   # identifier; critic (HDP) on kundur-wind
def test_network_gradients_match_finite_differences(shape):
    rng = np.random.default_rng(0)
    net = MLP(*shape, rng, out_scale=1.0)
    x = rng.normal(size=shape[0])
    dy = rng.normal(size=shape[2])
    y, h = net.forward(x)
    grads = net.param_grads(x, h, dy)
    for name in ("W1", "b2"):
        P = getattr(net, name)

        def f(v, P=P):
            saved = P.copy()
            P[...] = v
            out = float(dy @ net.forward(x)[0])
            P[...] = saved
            return out
        assert np.allclose(grads[name], _fd(f, P.copy()), atol=1e-7), name
    assert np.allclose(net.input_grad(h, dy), _fd(lambda v: float(dy @ net.forward(v)[0]), x), atol=1e-7)
    J = net.input_jacobian(h)
    assert np.allclose(J, np.array([_fd(lambda v, i=i: net.forward(v)[0][i], x) for i in range(shape[2])]), atol=1e-7)
    # batched rows give the sum of the per-row gradients
    X = rng.normal(size=(3, shape[0]))
    Y, H = net.forward(X)
    DY = rng.normal(size=(3, shape[2]))
    batch = net.param_grads(X, H, DY)
    rows = [net.param_grads(X[i], H[i], DY[i]) for i in range(3)]
    assert np.allclose(batch["W1"], sum(r["W1"] for r in rows))


def test_stage_cost_is_bounded_below_and_quadratic_in_every_channel():
    """Eq. 19 as printed is linear in the wind channels (no lower bound); the cost used here must be >= 0,
    zero only at rest, and grow quadratically in each channel, wind P and Q included."""
    ctrl = AdaptiveCriticWAC(ACDConfig())
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, ctrl.n_x))
    U = rng.uniform(-1, 1, size=(200, ctrl.n_u))
    assert np.all(ctrl.utility(X, U) >= 0)
    assert ctrl.utility(np.zeros(ctrl.n_x), np.zeros(ctrl.n_u)) == 0.0
    for j, ch in enumerate(ctrl.channels):
        e = np.zeros(ctrl.n_u)
        e[j] = 1.0
        x = rng.normal(size=ctrl.n_x)
        c0, c1, c2 = (float(ctrl.utility(x, a * e)) for a in (0.0, 0.5, 1.0))
        assert c2 - c0 == pytest.approx(4 * (c1 - c0)) and c1 > c0, ch     # pure quadratic, positive
    # the kinetic part: weights are the machines' inertia shares
    M = np.array(ctrl.spec.inertia)
    assert np.allclose(ctrl.q[:len(M)], M / M.mean())


def test_horizon_spans_an_inter_area_period():
    """The default discount's horizon (decision period / (1 - gamma)) against the inter-area period of the
    system it is trained on, from its eigenvalues (kundur-wind with PSS: 0.64 Hz, 1.56 s), not a constant."""
    from wadc.analysis.linear import electromechanical_modes, linearize
    from wadc.case.loader import load_case
    from wadc.sim.system import build_system
    cfg = ACDConfig()
    horizon = cfg.decide_every / cfg.frame_rate / (1 - cfg.gamma)
    inter_area = min(electromechanical_modes(linearize(build_system(load_case("kundur-wind"))).modes()),
                     key=lambda m: m.frequency_hz)
    assert 0.5 < inter_area.frequency_hz < 0.8
    assert horizon >= 1.0 / inter_area.frequency_hz


def test_decisions_and_delay_taps():
    """Decides every `decide_every` frames, holds in between; the taps hold the past decisions, newest first,
    and the frame age enters the information state."""
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=4, learn_online=False))
    ctrl.action.W2 *= 100
    rng = np.random.default_rng(0)
    decided = []
    for k in range(3 * (ctrl.config.u_taps + 2)):       # every tap filled, and one decision more
        st = WideAreaState(k / 60, k / 60 - 0.1, rng.normal(size=4) * 1e-3, rng.normal(size=2) * 1e-3, {})
        u = ctrl.act(st)
        assert np.all(np.abs(u) <= 0.1 + 1e-12)
        if k % 3 == 0:
            decided.append(u / 0.1)
        else:
            assert np.array_equal(u, decided[-1] * 0.1)
    nx, nu = ctrl.n_x, ctrl.n_u
    taps = ctrl.s[2 * nx:2 * nx + ctrl.config.u_taps * nu].reshape(ctrl.config.u_taps, nu)
    for i in range(ctrl.config.u_taps):
        assert np.allclose(taps[i], decided[-2 - i])
    assert ctrl.s[-1] == pytest.approx(0.1 / 0.3)


@pytest.mark.parametrize("horizon, weighted", [(1, False), (4, False), (4, True)])
def test_rollout_gradient_matches_finite_differences(horizon, weighted):
    """The action network's gradient through the identifier's rollout and the critic (HDP); with row weights,
    of the weighted mean."""
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=1))
    for net in (ctrl.identifier, ctrl.critic, ctrl.action):
        net.W2 *= 30.0
    rng = np.random.default_rng(2)
    S = rng.normal(size=(5, ctrl.n_s)) * 0.5
    anchor = rng.normal(size=(5, ctrl.n_u)) * 0.2
    w = rng.uniform(0.1, 3.0, 5) if weighted else None
    grads, _ = ctrl.rollout_gradient(S, horizon, anchor, rho=0.7, weights=w)
    ww = np.ones(5) if w is None else w

    def objective():
        return (ctrl.rollout_gradient(S, horizon, weights=w)[1]
                + 0.7 * np.sum(ww * np.sum((ctrl.policy(S)[0] - anchor) ** 2, axis=1)) / len(S))
    if weighted:      # one row's weight alone: that row's gradient, scaled
        one = ctrl.rollout_gradient(S[2:3], horizon, anchor[2:3], rho=0.7)[0]
        pick = ctrl.rollout_gradient(S, horizon, anchor, rho=0.7, weights=np.eye(5)[2] * 5)[0]
        for k in one:
            np.testing.assert_allclose(pick[k], one[k], rtol=1e-9, atol=1e-14)
        with pytest.raises(ValueError, match="weights"):
            ctrl.rollout_gradient(S, horizon, weights=np.ones(4))
    for name in ("W1", "b1", "W2", "b2"):
        P = getattr(ctrl.action, name)
        idx = rng.choice(P.size, min(P.size, 12), replace=False)
        for i in idx:
            old = P.flat[i]
            P.flat[i] = old + 1e-6
            fp = objective()
            P.flat[i] = old - 1e-6
            fm = objective()
            P.flat[i] = old
            assert grads[name].flat[i] == pytest.approx((fp - fm) / 2e-6, abs=1e-7, rel=1e-5), name


def test_pessimistic_tail_is_the_largest_critic_and_its_gradient():
    """rollout_gradient(tail_critics=...): the tail is the largest of the critics' estimates at each row, and the
    gradient is that objective's (finite differences); a copy of the controller's critic changes nothing."""
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=1))
    for net in (ctrl.identifier, ctrl.critic, ctrl.action):
        net.W2 *= 30.0
    other = copy.deepcopy(ctrl.critic)
    rng = np.random.default_rng(5)
    other.W2 += rng.normal(size=other.W2.shape) * 0.3
    S = rng.normal(size=(6, ctrl.n_s)) * 0.5
    g0, q0 = ctrl.rollout_gradient(S, 3)
    g1, q1 = ctrl.rollout_gradient(S, 3, tail_critics=[copy.deepcopy(ctrl.critic)])
    assert q1 == q0 and all(np.array_equal(g0[k], g1[k]) for k in g0)
    grads, q = ctrl.rollout_gradient(S, 3, tail_critics=[other])
    # the rows where the other critic is the larger one are charged its estimate
    ctrl_other = copy.deepcopy(ctrl)
    ctrl_other.critic = other
    per_row = [max(ctrl.rollout_gradient(S[b:b + 1], 3)[1], ctrl_other.rollout_gradient(S[b:b + 1], 3)[1])
               for b in range(6)]
    assert q == pytest.approx(np.mean(per_row), rel=1e-12)
    assert q > q0 and any(ctrl_other.rollout_gradient(S[b:b + 1], 3)[1] > ctrl.rollout_gradient(S[b:b + 1], 3)[1]
                          for b in range(6))
    for name in ("W1", "b2"):
        P = getattr(ctrl.action, name)
        for i in rng.choice(P.size, min(P.size, 8), replace=False):
            old = P.flat[i]
            P.flat[i] = old + 1e-6
            fp = ctrl.rollout_gradient(S, 3, tail_critics=[other])[1]
            P.flat[i] = old - 1e-6
            fm = ctrl.rollout_gradient(S, 3, tail_critics=[other])[1]
            P.flat[i] = old
            assert grads[name].flat[i] == pytest.approx((fp - fm) / 2e-6, abs=1e-7, rel=1e-5), name
    dhp = AdaptiveCriticWAC(ACDConfig(seed=1, mode="dhp"))
    with pytest.raises(ValueError, match="tail_critics"):
        dhp.rollout_gradient(S, 2, tail_critics=[copy.deepcopy(dhp.critic)])


def test_critic_ensemble_ends_the_actors_rollout_on_its_fitted_critics(monkeypatch):
    """train(critic_ensemble=K): K - 1 more critics, fitted on the same targets from their own initialisations,
    reach every rollout of the actor's objective; the kept controller has one critic."""
    seen = []
    original = AdaptiveCriticWAC.rollout_gradient

    def recording(self, S, horizon, anchor=None, rho=0.0, weights=None, tail_critics=None):
        seen.append([copy.deepcopy(c) for c in (tail_critics or [])])
        return original(self, S, horizon, anchor, rho, weights, tail_critics)
    monkeypatch.setattr(AdaptiveCriticWAC, "rollout_gradient", recording)
    budget = dict(n_identify=3, n_iter=1, episodes_per_iter=2, n_eval=1, n_val=1, actor_steps=2, t_end=4.0)
    ctrl, rep = train(ACDConfig(seed=4), seed=4, cache=SystemCache(), critic_ensemble=3, **budget)
    assert rep.critic_ensemble == 3 and len(seen) == 2 + 2 and all(len(t) == 2 for t in seen)
    fresh = MLP(ctrl.n_s, ctrl.critic.W1.shape[0], 1, np.random.default_rng(4 + 424242), out_scale=0.01)
    a, b = seen[0]
    assert not np.allclose(a.W1, fresh.W1) and not np.allclose(a.W1, b.W1)     # fitted, and not one another
    assert not np.allclose(a.W1, ctrl.critic.W1)
    for bad in (0, 1.5, True, -2):
        with pytest.raises(ValueError, match="critic_ensemble"):
            train(ACDConfig(seed=4), seed=4, cache=SystemCache(), critic_ensemble=bad)
    with pytest.raises(ValueError, match="critic_ensemble"):
        train(ACDConfig(seed=4, mode="dhp"), seed=4, cache=SystemCache(), critic_ensemble=2)


def _random_linear_part(ctrl, rng, size=0.3):
    """The aligned identifier's linear part made large enough to matter (fit_linear's job in training)."""
    if ctrl.config.id_align:
        ctrl.identifier.Lam[...] = rng.normal(size=ctrl.identifier.Lam.shape) * size


@pytest.mark.parametrize("mode", ["hdp", "dhp"])
@pytest.mark.parametrize("size, clipped", [(2.0, True), (0.01, False)])
@pytest.mark.parametrize("align", [0, 6])
def test_compiled_online_update_equals_the_numpy_reference(mode, size, clipped, align, monkeypatch):
    """The per-decision update (identifier, critic, rollout action step proximal to the run's anchor) in
    compiled code does the arithmetic of the batched numpy `learn`, and it moves every network; both
    branches of the gradient-norm clip (large states and actions: every network's step clipped; small: none);
    the plain identifier and the aligned one (id_align: its linear part a skip per frame age in the kernels)."""
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=1, mode=mode, online_horizon=3, lr_action=0.002, id_align=align))
    for net in (ctrl.identifier, ctrl.critic, ctrl.action):
        net.W2 *= 30.0
    rng = np.random.default_rng(0)
    _random_linear_part(ctrl, rng, 0.3 if size > 1 else 0.03)
    ctrl.anchor.W2 += rng.normal(size=ctrl.anchor.W2.shape) * 0.1     # the anchor term must count
    s, s1 = rng.normal(size=ctrl.n_s) * size, rng.normal(size=ctrl.n_s) * size
    s[-1], s1[-1] = 0.16 / 0.3, 0.17 / 0.3           # frame ages within the critic's reach (acting)
    u = rng.uniform(-0.5, 0.5, ctrl.n_u) * size
    ref, before = copy.deepcopy(ctrl), copy.deepcopy(ctrl.state_dict())
    u_out = np.empty(ctrl.n_u)
    J = ctrl._learn_compiled(s, u, s1, u_out)
    regimes = []
    plain_step = MLP.step

    def recording_step(self, grads, lr, clip=1.0):
        regimes.append(math.sqrt(sum(float(np.vdot(g, g)) for g in grads.values())) > clip)
        plain_step(self, grads, lr, clip)
    monkeypatch.setattr(MLP, "step", recording_step)
    monkeypatch.setattr(AlignedIdentifier, "step", recording_step)
    ref.learn(s[None], u[None], s1[None])
    assert len(regimes) == 3 and all(r == clipped for r in regimes), regimes
    for k, v in ctrl.state_dict().items():
        assert np.abs(v - before[k]).max() > 1e-9, k          # moved: by 1e4 x the agreement asked below
        assert np.allclose(v, ref.state_dict()[k], rtol=0, atol=1e-13), k
    assert np.allclose(u_out, ref.policy(s1[None])[0][0], atol=1e-13)
    if mode == "hdp":
        assert J == pytest.approx(float(ref.J(s1[None])[0][0]), abs=1e-12)


@pytest.mark.parametrize("mode", ["hdp", "dhp"])
@pytest.mark.parametrize("lr_action", [0.002, 0.0])
@pytest.mark.parametrize("ages", [(0.2333, 0.2333), (0.2333, 0.25), (0.13, 0.13 + 1 / 60), (0.3, 0.3),
                                  (0.0, 0.0), (0.31, 0.37), (0.37, 0.34)])
@pytest.mark.parametrize("align", [0, 4])
def test_compiled_update_reuses_predictions_only_where_they_are_the_same(mode, lr_action, ages, align):
    """The compiled update predicts the rest state at a frame age once and reuses it for every centre at that
    age (DHP's target, the action step, the decision), and the action step's P(s1) for the decision. Against
    the numpy reference, which predicts afresh every time: equal off-grid ages (reused), ages one frame apart
    (a lost frame or jitter: predicted again), whole steps, zero, and s1 beyond the reach (no action step, a
    silent decision) or s beyond it; with and without the online action step (without it nothing is reused
    from it). Same weights and decision to 1e-13."""
    # six taps: the reach 0.35 s that the ages straddle (the default's is 0.6 s; the mechanism is the same)
    # (align: the aligned identifier, whose lags at these ages reach past the taps)
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=4, mode=mode, online_horizon=3, lr_action=lr_action, u_taps=6,
                                       id_align=align))
    assert ctrl.reach * 0.3 == pytest.approx(0.35)
    for net in (ctrl.identifier, ctrl.critic, ctrl.action):
        net.W2 *= 30.0
    rng = np.random.default_rng(1)
    _random_linear_part(ctrl, rng)
    ctrl.anchor.W2 += rng.normal(size=ctrl.anchor.W2.shape) * 0.1
    s, s1 = rng.normal(size=ctrl.n_s) * 0.3, rng.normal(size=ctrl.n_s) * 0.3
    s[-1], s1[-1] = ages[0] / 0.3, ages[1] / 0.3
    u = rng.uniform(-0.3, 0.3, ctrl.n_u)
    ref, before = copy.deepcopy(ctrl), copy.deepcopy(ctrl.state_dict())
    u_out = np.empty(ctrl.n_u)
    ctrl._learn_compiled(s, u, s1, u_out)
    ref.learn(s[None], u[None], s1[None])
    acts = ages[1] <= 0.35
    assert np.abs(ctrl.action.W1 - before["action.W1"]).max() > 1e-9 if acts and lr_action else \
        np.array_equal(ctrl.action.W1, before["action.W1"])
    for k, v in ctrl.state_dict().items():
        assert np.allclose(v, ref.state_dict()[k], rtol=0, atol=1e-13), k
    assert np.allclose(u_out, ref.policy(s1[None])[0][0], rtol=0, atol=1e-13)
    assert np.abs(u_out).max() > 1e-3 if acts else not u_out.any()


def test_compiled_tanh_is_the_c_librarys():
    """acd._tanh writes out the C library's tanh (glibc's fdlibm algorithm on expm1) so that the compiled
    kernels call expm1 directly: the same numbers bit for bit, across its branches (|x| < 2**-55, < 1, < 22,
    beyond, signed zeros, infinities, NaN)."""
    import platform
    from wadc.control.acd import _tanh
    if platform.libc_ver()[0] != "glibc":
        pytest.skip("the bit-for-bit claim is about glibc's tanh")
    rng = np.random.default_rng(0)
    xs = np.concatenate([rng.normal(size=20000) * sc for sc in (1e-18, 1e-8, 0.1, 0.7, 1.0, 3.0, 15.0, 40.0)]
                        + [np.array([0.0, -0.0, 1.0, -1.0, 22.0, -22.0, 2.0 ** -55, -2.0 ** -55, 2.0 ** -56,
                                     np.nextafter(1.0, 0.0), np.nextafter(22.0, 0.0), np.inf, -np.inf])])
    got = np.array([_tanh(x) for x in xs])
    want = np.array([math.tanh(x) for x in xs])
    assert np.array_equal(got.view(np.int64), want.view(np.int64))
    assert math.isnan(_tanh(math.nan))


def test_online_action_step_is_on_for_dhp_and_off_for_hdp_by_default():
    """docs/control.md: online HDP action steps made the evaluation suite worse, DHP's better. By default an
    HDP critic adapts its identifier and critic online but not its policy; DHP adapts all three."""
    rng = np.random.default_rng(3)
    for mode, moves in (("hdp", False), ("dhp", True)):
        ctrl = AdaptiveCriticWAC(ACDConfig(seed=2, mode=mode))
        ctrl.action.W2 *= 30.0
        before = {k: v.copy() for k, v in ctrl.state_dict().items()}
        for k in range(12):
            ctrl.act(WideAreaState(k / 60, k / 60 - 0.05, rng.normal(size=4) * 2e-3, rng.normal(size=2) * 2e-3, {}))
        moved = {k: not np.array_equal(v, before[k]) for k, v in ctrl.state_dict().items()}
        assert moved["identifier.W1"] and moved["critic.W1"], mode
        assert moved["action.W1"] == moves, mode
    assert ACDConfig(lr_action=0.001).lr_action == 0.001


def test_weights_round_trip_and_validation(tmp_path):
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=3, mode="dhp", wind=False))
    path = ctrl.save(tmp_path / "w.npz")
    back = AdaptiveCriticWAC.load(path)
    assert back.config.mode == "dhp" and back.config.wind is False and back.channels == ctrl.channels
    for k, v in ctrl.state_dict().items():
        assert np.array_equal(v, back.state_dict()[k])
    arrays = dict(np.load(path, allow_pickle=False))
    bad = dict(arrays)
    bad["action.W1"] = np.zeros((3, 3))
    np.savez(tmp_path / "shape.npz", **bad)
    with pytest.raises(WeightsError, match="action.W1.*shape"):
        AdaptiveCriticWAC.load(tmp_path / "shape.npz")
    bad = dict(arrays)
    bad["critic.b2"] = np.full_like(arrays["critic.b2"], np.nan)
    np.savez(tmp_path / "nan.npz", **bad)
    with pytest.raises(WeightsError, match="critic.b2.*non-finite"):
        AdaptiveCriticWAC.load(tmp_path / "nan.npz")
    bad = dict(arrays)
    bad["action.W1"] = np.array([{"a": 1}], dtype=object)     # an object array inside the .npz (pickle)
    np.savez(tmp_path / "obj.npz", **bad)
    with pytest.raises(WeightsError, match="action.W1.*object array"):
        AdaptiveCriticWAC.load(tmp_path / "obj.npz")
    with pytest.raises(WeightsError, match="no such"):
        AdaptiveCriticWAC.load(tmp_path / "missing.npz")


def test_generator_only_variant_has_no_wind_channels():
    ctrl = AdaptiveCriticWAC(ACDConfig(wind=False, seed=4))
    assert ctrl.channels == ["G1.exc.vaux", "G2.exc.vaux", "G3.exc.vaux", "G4.exc.vaux"]
    assert ctrl.n_x == 6 and ctrl.n_u == 4


def test_sizes_follow_the_case_and_bad_states_are_named():
    spec = ACDSpec.from_case(load_case("kundur-textbook", variant="st1a-pss"))
    ctrl = AdaptiveCriticWAC(ACDConfig(), spec)
    assert (ctrl.n_x, ctrl.n_u) == (4, 4) and ctrl.identifier.W1.shape == (35, ctrl.n_s + 4)
    with pytest.raises(ValueError, match="expects 4"):
        ctrl.act(WideAreaState(0.0, 0.0, np.zeros(4), np.zeros(2), {}))
    with pytest.raises(ValueError, match="gamma"):
        ACDConfig(gamma=1.0).validate()
    with pytest.raises(ValueError, match="case 'kundur-textbook' has no wide-area actuator"):
        ACDSpec.from_case(load_case("kundur-textbook"))        # manual excitation: no exciter to drive


def test_disturbances_exclude_the_test_scenarios():
    for d in sample_disturbances(300, seed=5):
        assert not (d.kind == "fault" and d.target == "13")
        assert not (d.kind == "pulse" and d.target == "G2")


TINY = dict(n_identify=6, n_iter=2, episodes_per_iter=3, n_eval=3, n_val=2, actor_steps=8, t_end=6.0)


@pytest.fixture(scope="module")
def trained():
    return train(ACDConfig(seed=0), init="teacher", seed=0, cache=SystemCache(), **TINY)


def test_identifier_predicts_better_than_persistence(trained):
    # stated bound: held-out one-step RMSE at most 0.9 x that of predicting x(t+1) = x(t)
    _, rep = trained
    assert rep.identifier_rmse_heldout < 0.9 * rep.persistence_rmse_heldout


def test_training_report_and_reproducibility(trained):
    ctrl, rep = trained
    assert rep.init == "teacher" and len(rep.curve) == 3 and rep.curve[0]["episodes"] == 0
    assert rep.heldout_cost_init == rep.curve[0]["heldout_cost"]
    # the teacher imitation damps: better than no wide-area signal on the held-out disturbances
    assert rep.heldout_cost_init < rep.heldout_cost_none
    assert rep.heldout_ratio_init < 1.0 and np.isfinite(rep.heldout_ratio_trained)
    assert np.isfinite(rep.heldout_cost_trained)
    # the kept iteration is one the validation set preferred to the initial weights (the acceptance rule;
    # seed 0 of this budget accepts a step with the default 11 taps and 8-step identifier; seed 2 did with 6 and 1)
    assert rep.kept_iteration >= 1
    kept = rep.curve[rep.kept_iteration]
    assert kept["episodes"] > 0 and kept["validation_cost"] < rep.curve[0]["validation_cost"]
    for it, point in enumerate(rep.curve[1:], start=1):
        assert point["accepted"] == (it not in rep.rejected)
    again, rep2 = train(ACDConfig(seed=0), init="teacher", seed=0, cache=SystemCache(), **TINY)
    assert rep2.heldout_cost_trained == rep.heldout_cost_trained
    for k, v in ctrl.state_dict().items():
        assert np.array_equal(v, again.state_dict()[k])


def test_the_same_code_trains_on_a_second_system():
    """kundur-textbook st1a-pss: four machines, no wind farm, buses 1-11 (no test scenario there)."""
    ctrl, rep = train(ACDConfig(seed=0, wind=False), init="scratch", seed=0,
                      cache=SystemCache("kundur-textbook", variant="st1a-pss"),
                      buses=(5, 6, 7, 8, 9, 10, 11), **{**TINY, "n_identify": 8, "n_iter": 1})
    assert (ctrl.n_x, ctrl.n_u) == (4, 4)
    assert rep.identifier_rmse_heldout < rep.persistence_rmse_heldout
    assert len(rep.identifier_check["cases"]["0.4 s after a bus-8 fault"]) == 4
    assert np.isfinite(rep.heldout_cost_trained) and rep.heldout_cost_trained > 0


def test_dhp_costate_target_is_the_derivative_of_the_bellman_right_hand_side():
    """lambda_target(s) = d/ds [c(x, pi(s)) + gamma lambda(s')' s'(s, pi(s))], lambda(s') held fixed."""
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=5, mode="dhp"))
    for net in (ctrl.identifier, ctrl.critic, ctrl.action):
        net.W2 *= 30.0
    rng = np.random.default_rng(6)
    s = rng.normal(size=(1, ctrl.n_s)) * 0.5
    u = ctrl.policy(s)[0]
    s1 = ctrl.shift(s, ctrl.predict(s, u)[0], u)
    lam1 = ctrl.J(s1)[0][0]
    target = ctrl.critic_targets(s, u, s1)[0]

    def rhs(v):
        v = v[None]
        uv = ctrl.policy(v)[0]
        nxt = ctrl.shift(v, ctrl.predict(v, uv)[0], uv)
        return float(ctrl.utility(v[:, :ctrl.n_x], uv, learn=True)[0] + ctrl.config.gamma * lam1 @ nxt[0])
    assert np.allclose(target, _fd(rhs, s[0].copy()), atol=1e-6)


def _count_episodes(monkeypatch) -> list:
    """The simulated seconds of every episode training runs from now on (run_episode wrapped)."""
    import wadc.control.training as training
    seen = []
    real = training.run_episode

    def counting(system, disturbance, controller, t_end=8.0, pmu=None, step=1 / 240, supervisor=None):
        seen.append(t_end)
        return real(system, disturbance, controller, t_end, pmu, step, supervisor)
    monkeypatch.setattr(training, "run_episode", counting)
    return seen


@pytest.mark.parametrize("extra", [{}, {"validation_latencies": (0.05, 0.3), "validation": "relative"}])
def test_budget_counts_the_simulated_seconds_of_pretraining(monkeypatch, extra):
    """pretraining_simulated_seconds = every episode train() runs except the held-out evaluations it reports
    (initial weights, teacher, PSS alone, after each accepted step, final, the latency report)."""
    import wadc.control.training as training
    seen = _count_episodes(monkeypatch)
    budget = dict(n_identify=2, n_iter=2, episodes_per_iter=1, n_eval=1, n_val=1, t_end=1.5, actor_steps=2, **extra)
    _, rep = training.train(ACDConfig(seed=3), seed=3, cache=SystemCache(), **budget)
    accepted = budget["n_iter"] - len(rep.rejected)
    # initial weights, teacher, PSS alone, after each accepted step, final, and the critic check's recorded runs
    held_out = (3 + accepted + 1 + 1) * budget["n_eval"] * budget["t_end"]
    # and the report-only held-out costs at longer latencies (initial and kept weights)
    held_out += len(training.REPORT_LATENCIES) * 2 * min(budget["n_eval"], training.LATENCY_EPISODES) * budget["t_end"]
    # and the identifier check's pulse runs (their own length)
    held_out += sum(t.t_end for t in training.pulse_tasks(AdaptiveCriticWAC(ACDConfig(seed=3))))
    assert sum(seen) - held_out == pytest.approx(training.pretraining_simulated_seconds(**budget))
    from wadc.studies.reproduce import TRAINING
    assert training.pretraining_simulated_seconds(**TRAINING["full"]) == 1248.0


def test_stage_cost_terms_are_the_energy_function_in_cost_units():
    """Known answer: with the farm term off and a silent controller, the episode cost is energy_scale x the
    integral of the kinetic energy of analysis.energy; q_potential adds energy_scale x its potential, field
    and farm terms (clipped at 0), so the stage cost is the energy function in one unit."""
    from wadc.analysis.energy import energy_from_results
    from wadc.control.loop import Supervisor
    from wadc.control.training import Disturbance, energy_scale, episode_cost, run_episode
    from wadc.measurements.pmu import PMUConfig
    cache = SystemCache()
    d = Disturbance("fault", "7", 0.5, 0.08, 0.01, 10.5, 1.0)
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=0, q_wind=0.0, learn_online=False))
    ctrl.action.W2[...] = 0.0                                      # silent: u = 0
    sim, log = run_episode(cache.get(10.5, 1.0), d, ctrl, 4.0, PMUConfig(latency=0.05), supervisor=Supervisor())
    tr = energy_from_results(sim.results())
    td = log.t[::3]
    dt = 3 * (log.t[1] - log.t[0])
    keep = np.concatenate([[True], np.diff(tr.t) > 0])
    k = energy_scale(ctrl, 100.0)
    ke = np.interp(td, tr.t[keep], tr.kinetic[keep])
    assert episode_cost(sim, log, ctrl) == pytest.approx(k * ke.sum() * dt, rel=1e-3)
    ctrl.config.q_potential = 2.0
    pot = np.maximum(np.interp(td, tr.t[keep], (tr.potential + tr.field + tr.wind)[keep]), 0.0)
    assert pot.max() > 0.1 * ke.max()
    assert episode_cost(sim, log, ctrl) == pytest.approx(k * (ke.sum() + 2.0 * pot.sum()) * dt, rel=1e-3)


def test_pretraining_on_dask_gives_the_serial_weights():
    """The episodes of a stage are independent tasks: a 2-worker local Dask cluster trains the same weights,
    curve and report as this process (tiny budget)."""
    from wadc.studies.runner import Runner
    budget = dict(n_identify=3, n_iter=2, episodes_per_iter=2, n_eval=1, n_val=1, t_end=2.0, actor_steps=3)
    serial, rep_s = train(ACDConfig(seed=2), seed=2, cache=SystemCache(), **budget)
    with Runner(n_workers=2) as runner:
        assert runner.workers == 2
        dist, rep_d = train(ACDConfig(seed=2), seed=2, cache=SystemCache(), mapper=runner.map, **budget)
    assert rep_d.as_dict() == rep_s.as_dict()
    for k, v in serial.state_dict().items():
        assert np.array_equal(v, dist.state_dict()[k]), k


def test_train_on_an_existing_scheduler_gives_the_weights_of_a_run_in_process(tmp_path):
    """`wadc train --scheduler ADDRESS` (a cluster someone else started; here one of a worker process) gives
    the same weights as the same training in the calling process."""
    from distributed import LocalCluster
    from typer.testing import CliRunner

    from wadc.cli import app
    from wadc.io.weights import load_weights
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        r = CliRunner().invoke(app, ["train", "--quick", "--out", str(tmp_path / "remote"),
                                     "--scheduler", cluster.scheduler_address])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["train", "--quick", "--out", str(tmp_path / "here")])
    assert r.exit_code == 0, r.output
    for name in ("wac.npz", "wac-no-wind.npz"):
        a, b = load_weights(tmp_path / "remote" / name), load_weights(tmp_path / "here" / name)
        assert a.arrays.keys() == b.arrays.keys() and all(np.array_equal(a.arrays[k], b.arrays[k]) for k in a.arrays)
    r = CliRunner().invoke(app, ["train", "--quick", "--out", str(tmp_path / "gone"), "--scheduler",
                                 "tcp://127.0.0.1:9"])
    assert r.exit_code == 2 and "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in r.output


def test_train_command_refuses_contradictory_runner_options(tmp_path):
    from typer.testing import CliRunner
    from wadc.cli import app
    out = tmp_path / "w"
    r = CliRunner().invoke(app, ["train", "--out", str(out), "--workers", "0"])
    assert r.exit_code == 2 and "--workers must be >= 1" in r.output
    r = CliRunner().invoke(app, ["train", "--out", str(out), "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"])
    assert r.exit_code == 2 and "--scheduler" in r.output
    assert not out.exists()


def test_train_command_passes_the_teacher_gains_to_every_trained_critic(tmp_path, monkeypatch):
    """`wadc train --teacher-gains K_G K_P` reaches the configuration of every critic it trains (where the warm
    start's teacher law is built from them) and the gains are saved with the weights; bad gains are refused
    before any work. The training itself is replaced by untrained critics on the configurations it is given."""
    from typer.testing import CliRunner
    import wadc.studies.reproduce as rep
    from wadc.cli import app
    from wadc.control.training import TrainingReport
    from wadc.studies.paper import ACD_KEYS, acd_config
    seen = []

    def fake_train(config, **kwargs):
        seen.append((config.teacher_K_G, config.teacher_K_P))
        ctrl = AdaptiveCriticWAC(config)
        return ctrl, TrainingReport(mode=config.mode, curve=[{"episodes": 0, "heldout_cost": 1.0}],
                                    initial=copy.deepcopy(ctrl))
    monkeypatch.setattr(rep, "train", fake_train)
    out = tmp_path / "w"
    r = CliRunner().invoke(app, ["train", "--out", str(out), "--teacher-gains", "15", "7.5"])
    assert r.exit_code == 0, r.output
    assert len(seen) == len(rep.TRAINED["full"]) >= 4 and set(seen) == {(15.0, 7.5)}
    for key in [*rep.TRAINED["full"], "wac-init"]:
        cfg = AdaptiveCriticWAC.load(out / f"{key}.npz").config
        assert (cfg.teacher_K_G, cfg.teacher_K_P) == (15.0, 7.5), key
    for key in ACD_KEYS:
        cfg, _ = acd_config(key, 3, (15, 7.5))
        assert (cfg.teacher_K_G, cfg.teacher_K_P, cfg.seed) == (15.0, 7.5, 3)
    default, _ = acd_config("wac")
    assert (default.teacher_K_G, default.teacher_K_P) == (ACDConfig().teacher_K_G, ACDConfig().teacher_K_P)
    seen.clear()
    bad = tmp_path / "bad"
    r = CliRunner().invoke(app, ["train", "--out", str(bad), "--teacher-gains", "-1", "20"])
    assert r.exit_code == 2 and "--teacher-gains must be two finite numbers >= 0" in r.output and not seen
    assert not bad.exists()


def test_reproduce_command_passes_the_teacher_gains_to_its_training(tmp_path, monkeypatch):
    """`wadc reproduce --teacher-gains` reaches the training it runs; with --weights (no training) it is refused."""
    from typer.testing import CliRunner
    import wadc.studies.reproduce as rep
    from wadc.cli import app
    seen = []

    def fake_train_controllers(out, **kwargs):
        seen.append(kwargs.get("teacher_gains"))
        raise RuntimeError("stop after the training's arguments")
    monkeypatch.setattr(rep, "train_controllers", fake_train_controllers)
    out = tmp_path / "r"
    r = CliRunner().invoke(app, ["reproduce", "--out", str(out), "--teacher-gains", "15", "7.5"])
    assert seen == [(15.0, 7.5)] and "stop after the training's arguments" in r.output and not out.exists()
    (tmp_path / "w").mkdir()
    r = CliRunner().invoke(app, ["reproduce", "--out", str(out), "--weights", str(tmp_path / "w"),
                                 "--teacher-gains", "15", "7.5"])
    assert r.exit_code == 2 and "--teacher-gains sets the training" in r.output.replace("\n", " ")
    r = CliRunner().invoke(app, ["reproduce", "--out", str(out), "--teacher-gains", "nan", "1"])
    assert r.exit_code == 2 and "--teacher-gains must be two finite numbers" in r.output and len(seen) == 1


def test_reproduce_command_trains_on_the_workers_it_is_given(tmp_path, monkeypatch):
    """`wadc reproduce --workers N` trains on a local cluster of N workers (the Runner's map reaches the
    training); without it in this process; --workers with --weights, or below 1, is refused."""
    from typer.testing import CliRunner
    import wadc.studies.reproduce as rep
    import wadc.studies.runner as runner_module
    from wadc.cli import app
    made, seen = [], []

    class FakeRunner:
        def __init__(self, n_workers=None, scheduler=None, serial=False):
            made.append((n_workers, scheduler, serial))

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def map(self, fn, tasks, progress=None, context=None):
            return [fn(t) for t in tasks]

    def fake_train_controllers(out, **kwargs):
        seen.append(kwargs.get("mapper"))
        raise RuntimeError("stop after the training's arguments")
    monkeypatch.setattr(runner_module, "Runner", FakeRunner)
    monkeypatch.setattr(rep, "train_controllers", fake_train_controllers)
    out = tmp_path / "r"
    r = CliRunner().invoke(app, ["reproduce", "--out", str(out), "--workers", "3"])
    assert "stop after the training's arguments" in r.output and made == [(3, None, False)]
    assert seen and getattr(seen[0], "__self__", None).__class__ is FakeRunner
    made.clear()
    r = CliRunner().invoke(app, ["reproduce", "--out", str(out)])
    assert made == [(None, None, True)]
    (tmp_path / "w").mkdir()
    r = CliRunner().invoke(app, ["reproduce", "--out", str(out), "--weights", str(tmp_path / "w"), "--workers", "2"])
    assert r.exit_code == 2 and "--workers sets the training" in r.output.replace("\n", " ")
    r = CliRunner().invoke(app, ["reproduce", "--out", str(out), "--workers", "0"])
    assert r.exit_code != 0 and "--workers must be >= 1" in r.output and not out.exists()


def test_each_critic_is_trained_with_its_recipe(tmp_path, monkeypatch):
    """`wadc train` / `reproduce` train `wac-scratch` with its own recipe at the full budget (ACD_RECIPES) and
    every other critic, and every critic at the quick budget, with the budget alone; training.json says which."""
    import json
    import wadc.studies.reproduce as rep
    from wadc.control.training import BUDGETS, TrainingReport
    from wadc.studies.paper import ACD_RECIPES, acd_training
    seen = {}

    def fake_train(config, init, seed, cache, progress, mapper, **kwargs):
        key = ("wac-scratch" if init == "scratch" else "wac-dhp" if config.mode == "dhp"
               else "wac" if config.wind else "wac-no-wind")
        seen[key] = kwargs
        ctrl = AdaptiveCriticWAC(config)
        report = TrainingReport(init=init, mode=config.mode, curve=[{"episodes": 0, "heldout_cost": 1.0}])
        report.initial = ctrl
        return ctrl, report
    monkeypatch.setattr(rep, "train", fake_train)
    rep.train_controllers(tmp_path / "full", budget="full")
    assert set(seen) == {"wac", "wac-no-wind", "wac-scratch", "wac-dhp"}
    assert seen["wac-scratch"] == {**BUDGETS["full"], **ACD_RECIPES["wac-scratch"]} != BUDGETS["full"]
    assert seen["wac-scratch"]["n_iter"] == 30 and seen["wac-scratch"]["horizon"] == 16
    assert all(seen[k] == BUDGETS["full"] for k in ("wac", "wac-no-wind", "wac-dhp"))
    written = json.loads((tmp_path / "full" / "training.json").read_text())
    assert written["wac-scratch"]["recipe"]["step_scales"] == [0.25, 0.5, 1.0, 2.0]
    assert written["wac"]["recipe"] == BUDGETS["full"]
    seen.clear()
    rep.train_controllers(tmp_path / "quick", budget="quick")
    assert set(seen) == {"wac", "wac-no-wind"} and all(v == BUDGETS["quick"] for v in seen.values())
    assert acd_training("wac-scratch", "quick") == BUDGETS["quick"]
    with pytest.raises(KeyError, match="no training budget 'huge'"):
        acd_training("wac", "huge")
    with pytest.raises(KeyError, match="no adaptive-critic configuration for 'lqr'"):
        acd_training("lqr")


def test_frozen_ablations_run_their_base_weights_with_learning_off(trained):
    from wadc.studies.paper import FROZEN, Study
    ctrl, _ = trained
    study = Study()
    study.weights.update({base: ctrl for base in FROZEN.values()})
    for key, base in FROZEN.items():
        frozen, learning = study.controller(key), study.controller(base)
        assert frozen.learning is False and learning.learning is True, key
        assert frozen is not ctrl and learning is not ctrl          # each run starts from a copy
        for k, v in ctrl.state_dict().items():
            assert np.array_equal(v, frozen.state_dict()[k]), (key, k)


class _HalfGain:
    """A latency schedule that lets half of every decision through, at any frame age."""

    local_decay = 1.0

    def alpha(self, age):
        return 0.5

    def certified_range(self):
        return 1.0


def test_online_learning_skips_transitions_the_supervisor_changed(trained):
    """Online updates treat decision-to-decision steps as transitions under the decided action: with the
    supervisor passing the decisions unchanged the critic and identifier learn; with it halving them
    (latency schedule) no update may use a step after a non-zero decision (halving changed it); a zero
    decision at rest, before the fault, is applied as decided."""
    from wadc.control.loop import Supervisor, run_closed_loop
    from wadc.measurements.pmu import PMUConfig
    from wadc.sim.scenario import add_scenario
    from wadc.sim.simulator import Simulator
    from wadc.sim.system import build_system
    from wadc.case.loader import load_case
    base, _ = trained
    system = build_system(load_case("kundur-wind"))
    runs = {}
    for name, sup in (("as decided", Supervisor(harm=None)),
                      ("halved", Supervisor(harm=None, schedule=_HalfGain()))):
        ctrl = copy.deepcopy(base)
        ctrl.learning = True
        ctrl.record = []
        sim = Simulator(system, step=1 / 240)
        add_scenario(sim, system.case, "case2-fault")
        run_closed_loop(sim, ctrl, 2.0, pmu=PMUConfig(latency=0.05), supervisor=sup)
        moved = max(float(np.abs(v - base.state_dict()[k]).max()) for k, v in ctrl.state_dict().items())
        # changed by halving, as the loop judges it (rtol 1e-9, atol 1e-12 pu); at rest the output is ~1e-15
        c = [r[1] * ctrl.config.u_max for r in ctrl.record if r is not None]
        nonzero = [not np.allclose(0.5 * v, v, rtol=1e-9, atol=1e-12) for v in c]
        runs[name] = (ctrl.decisions, ctrl.skipped_updates, moved, sum(nonzero[:-1]))
        if name == "halved":
            # the same learning replayed on the unchanged transitions only, in order: the run's weights must
            # be exactly these (a gate that counted a changed transition as skipped but learnt from it, or
            # skipped an unchanged one, ends elsewhere)
            recs = ctrl.record[len(ctrl.record) - 1 - ctrl.record[::-1].index(None) + 1:]
            ref = copy.deepcopy(base)
            ref.reset()
            buf = np.empty(ref.n_u)
            for k in range(len(recs) - 1):
                if not nonzero[k]:
                    ref._learn_compiled(recs[k][0], recs[k][1], recs[k + 1][0], buf)
            replay = ref.state_dict()
            for k, v in ctrl.state_dict().items():
                assert np.array_equal(v, replay[k]), k
    decisions, skipped, moved, _ = runs["as decided"]
    assert decisions > 30 and skipped <= 1 and moved > 0, runs      # the first frames come before the first decision
    decisions, skipped, moved, changed = runs["halved"]
    assert changed >= 15 and skipped == changed, runs


def test_the_policy_is_silent_at_rest_at_every_frame_age(trained):
    """No deviation and no action in flight: no output, whatever the frame age (a wide-area damper must not
    move the operating point); away from rest the age still shapes the output."""
    ctrl, _ = trained
    for age in (0.0, 0.05, 0.15, 0.3, 0.6):
        s = np.zeros(ctrl.n_s)
        s[-1] = age / 0.3
        assert np.array_equal(ctrl.policy(s[None])[0][0], np.zeros(ctrl.n_u)), age
        u = np.empty(ctrl.n_u)
        _decide(ctrl.config.predict, 0.3 / ctrl.step_s, ctrl.reach, ctrl.n_x, ctrl.n_u, ctrl.config.u_taps,
                *ctrl._identifier_weights(), ctrl.action.W1, ctrl.action.b1, ctrl.action.W2, ctrl.action.b2, ctrl.critic.W1,
                ctrl.critic.b1, ctrl.critic.W2, ctrl.critic.b2, s, u, False)
        assert np.abs(u).max() < 1e-14, age          # compiled: the same sums in another order
    s = np.zeros((2, ctrl.n_s))
    s[:, 0] = 1.0
    s[:, -1] = (0.0, 1.0)
    u = ctrl.policy(s)[0]
    assert np.abs(u[0]).max() > 1e-3 and not np.allclose(u[0], u[1])


def test_prediction_to_the_present_rolls_the_identifier_over_the_frame_age():
    """Known answer: an identifier that predicts a constant step c per decision moves the newest frame by
    n c over a frame age of n decisions (n = age / 50 ms, linear between whole steps) and the previous frame
    by (n - 1) c; the taps (actions in flight) are kept, the age becomes 0. Without ``predict``: s itself."""
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=0))
    nx, ns = ctrl.n_x, ctrl.n_s
    c = np.linspace(-0.3, 0.2, nx)
    ctrl.identifier.W2[...] = 0.0
    ctrl.identifier.b2[...] = c
    rng = np.random.default_rng(1)
    for n in (0.0, 1.0, 2.4, 3.0, 6.0):
        s = rng.normal(size=ns)
        s[-1] = n * ctrl.step_s / 0.3
        p = ctrl.predict_present(s)
        assert np.allclose(p[:nx], s[:nx] + n * c, atol=1e-12), n
        prev = s[:nx] + (n - 1) * c if n >= 1 else (1 - n) * s[nx:2 * nx] + n * s[:nx]
        assert np.allclose(p[nx:2 * nx], prev, atol=1e-12), n
        assert np.array_equal(p[2 * nx:-1], s[2 * nx:-1]) and p[-1] == 0.0
    s[-1] = (ctrl.config.u_taps + 3) * ctrl.step_s / 0.3   # beyond the actions in flight known (u_taps): capped
    assert np.allclose(ctrl.predict_present(s)[:nx], s[:nx] + ctrl.config.u_taps * c)
    off = AdaptiveCriticWAC(ACDConfig(seed=0, predict=False))
    assert np.array_equal(off.predict_present(s), s)


@pytest.mark.parametrize("align", [0, 6])
def test_prediction_gradient_and_compiled_decision_match_the_reference(align):
    """present_vjp is the transpose of the prediction's Jacobian (finite differences, the frame age's column
    included); the compiled decision equals the numpy policy through the prediction at every age; with the plain
    and the aligned identifier (whose derivative through the alignment's dependence on the age is left out, so
    its age column is not compared)."""
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=3, id_align=align))
    for net in (ctrl.identifier, ctrl.action):
        net.W2 *= 30.0
    rng = np.random.default_rng(4)
    _random_linear_part(ctrl, rng, 0.1)
    a, c = ctrl.action, ctrl.critic
    for age in (0.01, 0.07, 0.16, 0.23, 0.29):          # off the whole steps (kinks of the interpolation)
        s = rng.normal(size=ctrl.n_s) * 0.5
        s[-1] = age / 0.3
        g = rng.normal(size=ctrl.n_s)
        _, tape = ctrl.predict_present(s[None], tape=True)
        vjp = ctrl.present_vjp(tape, g[None])[0]
        fd = _fd(lambda v: float(g @ ctrl.predict_present(v)), s.copy())
        cols = slice(None, -1) if align else slice(None)
        assert np.allclose(vjp[cols], fd[cols], atol=1e-6), age
        u = np.empty(ctrl.n_u)
        _decide(True, 0.3 / ctrl.step_s, ctrl.reach, ctrl.n_x, ctrl.n_u, ctrl.config.u_taps, *ctrl._identifier_weights(),
                a.W1, a.b1, a.W2, a.b2, c.W1, c.b1, c.W2, c.b2, s, u, False)
        assert np.allclose(u, ctrl.policy(s[None])[0][0], atol=1e-13), age
        if age >= 0.15:                              # the prediction matters there
            assert not np.allclose(u, centred_policy(ctrl.action, s[None])[0][0], atol=1e-3), age


@pytest.fixture(scope="module")
def identified():
    """Identification (24 PRBS episodes: the k-step prediction needs a better identifier than TINY's 6) and
    the warm start on the predicted state; no critic iterations (about 6 s)."""
    return train(ACDConfig(seed=2), init="teacher", seed=2, cache=SystemCache(), n_identify=24, n_iter=0,
                 episodes_per_iter=1, n_eval=1, n_val=1, actor_steps=0, t_end=8.0)[0]


def test_the_prediction_to_the_present_is_what_certifies_the_critic_at_300_ms(identified):
    """control/certify.py linearises the critic's whole policy, the prediction included: at 300 ms of frame
    age the warm-started critic acts (inter-area zeta >= 0.10 and above PSS alone's); the same weights acting
    on the received frame, or with the identifier's prediction reversed, are not certified there."""
    from wadc.control.certify import latency_schedule
    from wadc.control.pod import linearize_wide_area
    from wadc.sim.system import build_system
    ctrl = copy.deepcopy(identified)
    wa = linearize_wide_area(build_system(load_case("kundur-wind")))
    assert ctrl.config.predict

    def cert(c):
        return latency_schedule(c, wa, 1 / 60, delays=[18]).certify(18)
    on = cert(ctrl)
    assert on.alpha >= 0.5 and on.modes.zeta_inter_area >= 0.10, on.reason
    d = int(round(ctrl.reach * 0.3 * 60)) + 6      # 100 ms beyond the reach (0.6 s with the default 11 taps): silent
    beyond = latency_schedule(ctrl, wa, 1 / 60, delays=[d]).certify(d)
    assert beyond.alpha == 0.0 and "less than 0.01 above" in beyond.reason, beyond.reason
    ctrl.config.predict = False
    assert cert(ctrl).alpha == 0.0
    ctrl.config.predict = True
    ctrl.identifier.W2 *= -1.0                       # the prediction runs the wrong way
    ctrl.identifier.b2 *= -1.0
    assert cert(ctrl).alpha == 0.0


def test_weights_record_the_prediction_and_older_files_act_on_the_received_frame(tmp_path):
    """`predict` and `frame_rate` go to the weights header; a file saved before they existed loads acting on
    the received frame (its action network never saw a predicted state); bad values are named."""
    from dataclasses import replace
    from wadc.io.weights import load_weights, save_weights
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=3))
    ctrl.action.W2 *= 30.0
    ctrl.identifier.W2 *= 30.0
    path = ctrl.save(tmp_path / "w.npz")
    w = load_weights(path)
    assert w.config["predict"] is True and w.config["frame_rate"] == 60.0
    back = AdaptiveCriticWAC.load(path)
    s = np.random.default_rng(0).normal(size=(1, ctrl.n_s)) * 0.5
    s[0, -1] = 0.2 / 0.3
    assert back.config.predict and np.array_equal(back.policy(s)[0], ctrl.policy(s)[0])
    old = {k: v for k, v in w.config.items() if k not in ("predict", "frame_rate")}
    save_weights(tmp_path / "old.npz", replace(w, config=old))
    legacy = AdaptiveCriticWAC.load(tmp_path / "old.npz")
    assert legacy.config.predict is False
    assert np.array_equal(legacy.policy(s)[0], centred_policy(ctrl.action, s)[0])
    assert not np.allclose(legacy.policy(s)[0], ctrl.policy(s)[0], atol=1e-3)
    for field_, value, msg in (("frame_rate", 0.0, "frame_rate must be positive"), ("predict", "yes", "predict")):
        save_weights(tmp_path / "bad.npz", replace(w, config={**w.config, field_: value}))
        with pytest.raises(WeightsError, match=f"bad.npz.*{msg}"):
            AdaptiveCriticWAC.load(tmp_path / "bad.npz")


def test_the_critic_is_silent_beyond_the_reach_of_its_prediction():
    """Frames older than one decision beyond the actions in flight ((11 + 1) x 50 ms = 0.6 s by default) cannot be
    predicted to the present:
    the policy is 0 there (numpy and compiled) and the online action step does nothing; within the reach it
    acts. Without ``predict`` there is no such limit."""
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=1, mode="dhp", online_horizon=3))
    for net in (ctrl.identifier, ctrl.critic, ctrl.action):
        net.W2 *= 30.0
    reach = (ctrl.config.u_taps + 1) * 0.05
    assert ctrl.reach * 0.3 == pytest.approx(reach) and reach == pytest.approx(0.6)
    rng = np.random.default_rng(0)
    s = rng.normal(size=(3, ctrl.n_s)) * 0.5
    s[:, -1] = np.array([reach - 0.01, reach + 0.01, reach + 0.15]) / 0.3
    us = ctrl.policy(s)[0]
    assert np.abs(us[0]).max() > 1e-3 and not us[1:].any()
    assert not np.any(ctrl.rollout_gradient(s[1:], 3)[0]["W1"])
    before = {k: getattr(ctrl.action, k).copy() for k in MLP.PARAMS}
    u_out = np.empty(ctrl.n_u)
    ctrl._learn_compiled(s[1], us[1], s[2], u_out)
    assert not u_out.any()
    assert all(np.array_equal(getattr(ctrl.action, k), before[k]) for k in MLP.PARAMS)
    off = copy.deepcopy(ctrl)
    off.config.predict = False
    assert np.abs(off.policy(s)[0][1:]).max() > 1e-3


def test_initial_weights_are_kept_saved_and_run_as_wac_init(trained, tmp_path):
    """`wac-init`: the weights train() started the critic iterations from. Their held-out cost, re-run from
    the saved file, is training's heldout_cost_init; the key resolves (learning online, as `wac` does); the
    held-out cost at the report latencies is there for both weights."""
    from wadc.control.training import (HELDOUT_SEED_OFFSET, TRAIN_FAULT_BUSES, TRAIN_PULSE_GENS, EpisodeTask,
                                       REPORT_LATENCIES, run_episode_task)
    from wadc.measurements.pmu import PMUConfig
    from wadc.studies.paper import Study
    ctrl, rep = trained
    assert "initial" not in rep.as_dict()
    rep.initial.save(tmp_path / "wac-init.npz", label="wac-init")
    init = AdaptiveCriticWAC.load(tmp_path / "wac-init.npz", label="wac-init")
    assert any(not np.array_equal(v, ctrl.state_dict()[k]) for k, v in init.state_dict().items())
    cache = SystemCache()
    d_eval = sample_disturbances(TINY["n_eval"], 0 + HELDOUT_SEED_OFFSET, TRAIN_FAULT_BUSES, TRAIN_PULSE_GENS)  # seed 0's
    costs = [run_episode_task(EpisodeTask(d, copy.deepcopy(init), PMUConfig(latency=0.05, seed=0), TINY["t_end"],
                                          yardstick=init), cache).cost for d in d_eval]
    assert np.mean(costs) == pytest.approx(rep.heldout_cost_init, rel=1e-12)
    study = Study()
    study.weights["wac-init"] = init
    run = study.controller("wac-init")
    assert run.learning is True and run is not init
    assert set(rep.heldout_cost_init_latency) == set(rep.heldout_cost_trained_latency) == {f"{x:g}" for x in
                                                                                          REPORT_LATENCIES}
    assert all(np.isfinite(v) for v in [*rep.heldout_cost_init_latency.values(),
                                        *rep.heldout_cost_trained_latency.values()])


def test_prediction_carries_the_actions_in_flight():
    """Known answer with an identifier that reads only the taps: hidden unit 0 reads channel 0 of the newest
    tap (u_{k-1}) into x_0, hidden unit 1 channel 0 of the oldest tap (u_{k-L}) into x_1 (W2 the identity on
    them, b2 = 0). Rolled n decisions (the new decisions 0, the taps shifting), x_0 moves by tanh(e u_{k-1})
    once n >= 1, x_1 by the sum of tanh(e u_{k-L+r}) over the r < n steps: one term per action in flight
    that reaches the oldest tap. No age, no move."""
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=0))
    nx, nu, L = ctrl.n_x, ctrl.n_u, ctrl.config.u_taps
    idf = ctrl.identifier
    for name in MLP.PARAMS:
        getattr(idf, name)[...] = 0.0
    e = 0.3
    newest, oldest = 2 * nx, 2 * nx + (L - 1) * nu           # channel 0 of u_{k-1} and of u_{k-L}
    idf.W1[0, newest] = e
    idf.W1[1, oldest] = e
    idf.W2[0, 0] = idf.W2[1, 1] = 1.0
    rng = np.random.default_rng(5)
    s = rng.normal(size=ctrl.n_s)
    taps = s[2 * nx:2 * nx + L * nu].reshape(L, nu)[:, 0]       # taps[m]: u_{k-1-m}, channel 0
    for n in range(L + 1):
        s[-1] = n * ctrl.step_s / 0.3
        p = ctrl.predict_present(s)
        move0 = np.tanh(e * taps[0]) if n >= 1 else 0.0
        move1 = sum(np.tanh(e * taps[L - 1 - r]) for r in range(n))
        assert p[0] - s[0] == pytest.approx(move0, abs=1e-12), n
        assert p[1] - s[1] == pytest.approx(move1, abs=1e-12), n
        assert np.array_equal(p[2:nx], s[2:nx]), n
        if n:
            assert abs(move1) > 1e-3, n
        # the compiled decision sees the same prediction (the action network on it)
        a, c = ctrl.action, ctrl.critic
        u = np.empty(nu)
        _decide(True, 0.3 / ctrl.step_s, ctrl.reach, nx, nu, L, *ctrl._identifier_weights(), a.W1, a.b1, a.W2, a.b2,
                c.W1, c.b1, c.W2, c.b2, s.copy(), u, False)
        assert np.allclose(u, ctrl.policy(s[None])[0][0], atol=1e-13), n
        _, tape = ctrl.predict_present(s[None], tape=True)
        g = rng.normal(size=ctrl.n_s)
        if 0 < n < L:     # off the kinks of the interpolation only at whole n: perturb the age a little
            s2 = s.copy()
            s2[-1] += 0.1 * ctrl.step_s / 0.3
            _, tape = ctrl.predict_present(s2[None], tape=True)
            vjp = ctrl.present_vjp(tape, g[None])[0]
            assert np.allclose(vjp, _fd(lambda v: float(g @ ctrl.predict_present(v)), s2.copy()), atol=1e-6), n
            assert abs(vjp[oldest]) > 1e-3, n           # the gradient reaches the taps


def test_a_rejected_iteration_undoes_the_identifier_refit():
    """With the prediction to the present the identifier is part of the policy, so a rejected step undoes
    its refit too: one iteration with an actor step far too large (rejected) ends with the identifier of the
    same training stopped before the iterations (same identification episodes, same fit)."""
    budget = dict(n_identify=3, episodes_per_iter=2, n_eval=1, n_val=1, actor_steps=5, t_end=4.0)
    none, _ = train(ACDConfig(seed=4), seed=4, cache=SystemCache(), n_iter=0, **budget)
    one, rep = train(ACDConfig(seed=4), seed=4, cache=SystemCache(), n_iter=1, actor_lr=1.0, **budget)
    assert rep.rejected == [1] and rep.kept_iteration == 0
    # one held-out episode: the per-episode ratio to local control alone is the ratio of the costs
    assert rep.heldout_ratio_init == pytest.approx(rep.heldout_cost_init / rep.heldout_cost_none, rel=1e-12)
    assert rep.heldout_ratio_trained == pytest.approx(rep.heldout_cost_trained / rep.heldout_cost_none, rel=1e-12)
    for k in MLP.PARAMS:
        assert np.array_equal(getattr(one.identifier, k), getattr(none.identifier, k)), k
    for k in MLP.PARAMS:
        assert np.array_equal(getattr(one.action, k), getattr(none.action, k)), k


def test_reject_lr_factor_one_keeps_the_actor_learning_rate_after_a_rejection():
    """The acceptance rule's step-size cut is an option (docs/critic-experiments.md, session 7): with factor 1 a rejected
    step (an actor step far too large, as in the test above) leaves the actor's learning rate where it was."""
    budget = dict(n_identify=3, episodes_per_iter=2, n_eval=1, n_val=1, actor_steps=5, t_end=4.0)
    _, rep = train(ACDConfig(seed=4), seed=4, cache=SystemCache(), n_iter=1, actor_lr=1.0, reject_lr_factor=1.0,
                   **budget)
    assert rep.rejected == [1]
    assert rep.curve[-1]["actor_lr"] == 1.0
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match="reject_lr_factor"):
            train(ACDConfig(seed=4), seed=4, cache=SystemCache(), reject_lr_factor=bad)


def test_line_search_keeps_the_step_multiple_the_validation_prefers():
    """step_scales: each iteration's action step is tried at those multiples on the validation set; the lowest is
    the candidate, accepted only below the current policy's validation cost (docs/critic-experiments.md, session 10)."""
    tried_weights = []

    def mapper(fn, tasks, progress=None, context=None):
        if tasks and tasks[0].learn_cost:
            tried_weights.append({k: getattr(tasks[0].controller.action, k).copy() for k in MLP.PARAMS})
        return serial_map(fn, tasks, progress, context)
    order = ["4", "2", "1"]                   # the step as the actor took it last: the kept one must be set again
    # the teacher of sessions 1-10 (gains 10) and the information state, identifier and training latency of
    # sessions 1-14 (6 taps, one-step fit, 0-0.3 s): this seed and budget then take a longer step and keep it
    ctrl, rep = train(ACDConfig(seed=2, teacher_K_G=10.0, teacher_K_P=10.0, u_taps=6, id_horizon=1), init="teacher",
                      seed=2, cache=SystemCache(), step_scales=(4, 2, 1), mapper=mapper, max_latency=0.3, **TINY)
    assert rep.step_scales == [4.0, 2.0, 1.0] and len(tried_weights) == 1 + 3 * TINY["n_iter"]
    w0, (w4, w2, w1) = tried_weights[0], tried_weights[1:4]       # iteration 1 starts from the initial policy
    for k in MLP.PARAMS:                      # the multiples lie on one line through the start, at 1 : 2 : 4
        step = w1[k] - w0[k]
        assert np.abs(step).max() > 0
        np.testing.assert_allclose(w2[k] - w0[k], 2 * step, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(w4[k] - w0[k], 4 * step, rtol=1e-9, atol=1e-15)
    previous = rep.curve[0]["validation_cost"]
    for it, point in enumerate(rep.curve[1:], start=1):
        tried = point["step_validation"]
        assert sorted(tried) == ["1", "2", "4"]
        best = min(tried, key=tried.get)
        assert point["accepted"] == (tried[best] < previous) == (it not in rep.rejected)
        if point["accepted"]:
            assert point["step_scale"] == float(best) and point["validation_cost"] == tried[best]
            previous = tried[best]
        else:
            assert point["step_scale"] == 0.0 and point["validation_cost"] == previous
    # this seed and budget take a longer step than the one the actor made, and keep it
    assert any(p["accepted"] and p["step_scale"] != 1.0 for p in rep.curve[1:])
    kept = rep.curve[rep.kept_iteration]
    chosen = tried_weights[1 + 3 * (rep.kept_iteration - 1) + order.index(f"{kept['step_scale']:g}")]
    for k in MLP.PARAMS:
        assert np.array_equal(getattr(ctrl.action, k), chosen[k]), k
    assert kept["step_scale"] != 1.0          # so the kept weights are not the last ones tried
    for bad in ((), (0,), (-1.0, 2.0), (math.nan,), (True,), (1, 1.0), 2.0):
        with pytest.raises(ValueError, match="step_scales"):
            train(ACDConfig(seed=2), seed=2, cache=SystemCache(), step_scales=bad)


@pytest.mark.parametrize("validation", ["absolute", "relative"])
def test_a_diverged_validation_episode_rejects_the_step(validation):
    """The mean over the validation episodes that completed would let a step that diverges look cheap: a
    diverged episode makes the candidate's validation cost infinite. Here every validation of a trained policy
    has a diverged episode, the others cost nothing: no step may be accepted."""
    calls = {"policy": 0}

    def mapper(fn, tasks, progress=None, context=None):
        out = serial_map(fn, tasks, progress, context)
        if tasks and tasks[0].learn_cost and isinstance(tasks[0].controller, AdaptiveCriticWAC):
            calls["policy"] += 1
            if calls["policy"] > 1:           # the initial policy's validation is left as it is
                out = [EpisodeResult(skipped="diverged (injected)")] + [EpisodeResult(cost=0.0) for _ in out[1:]]
        return out
    budget = dict(n_identify=3, n_iter=2, episodes_per_iter=2, n_eval=1, n_val=2, actor_steps=5, t_end=4.0)
    _, rep = train(ACDConfig(seed=4), seed=4, cache=SystemCache(), mapper=mapper, validation=validation, **budget)
    assert calls["policy"] == 3
    assert rep.rejected == [1, 2] and rep.kept_iteration == 0
    assert all(p["step_validation"]["1"] == math.inf for p in rep.curve[1:])


def test_relative_validation_weighs_each_episode_by_local_controls_cost():
    """validation="relative": the validation cost is the mean over the validation episodes of the policy's cost
    over local control alone's on the same episode (each disturbance counts alike, as runs do in the suite)."""
    seen = []

    def mapper(fn, tasks, progress=None, context=None):
        out = serial_map(fn, tasks, progress, context)
        if tasks and tasks[0].learn_cost:
            seen.append((type(tasks[0].controller).__name__, np.array([r.cost for r in out])))
        return out
    budget = dict(n_identify=3, n_iter=1, episodes_per_iter=2, n_eval=1, n_val=3, actor_steps=5, t_end=4.0)
    _, rep = train(ACDConfig(seed=4), seed=4, cache=SystemCache(), mapper=mapper, validation="relative", **budget)
    (local, c_local), (policy, c_init) = seen[:2]
    assert (local, policy) == ("NoWideArea", "AdaptiveCriticWAC")
    assert c_local.std() > 0.2 * c_local.mean()          # episodes of different size: the weighting matters
    assert rep.curve[0]["validation_cost"] == pytest.approx(np.mean(c_init / c_local), rel=1e-12)
    assert rep.curve[1]["step_validation"]["1"] == pytest.approx(np.mean(seen[2][1] / c_local), rel=1e-12)
    with pytest.raises(ValueError, match="validation"):
        train(ACDConfig(seed=4), seed=4, cache=SystemCache(), validation="median")


@pytest.mark.parametrize("validation", ["absolute", "relative"])
def test_validation_at_several_latencies_is_the_mean_over_them(validation):
    """validation_latencies: the validation set runs at each latency given (fixed-latency PMUs, heldout_pmu), and
    the validation cost is the mean over the latencies of what one latency's would be; 50 ms alone is the default."""
    seen = []

    def mapper(fn, tasks, progress=None, context=None):
        out = serial_map(fn, tasks, progress, context)
        if tasks and tasks[0].learn_cost:
            seen.append((type(tasks[0].controller).__name__, tasks[0].pmu.latency, np.array([r.cost for r in out])))
        return out
    budget = dict(n_identify=3, n_iter=1, episodes_per_iter=2, n_eval=1, n_val=2, actor_steps=5, t_end=4.0)
    _, rep = train(ACDConfig(seed=4), seed=4, cache=SystemCache(), mapper=mapper, validation=validation,
                   validation_latencies=(0.05, 0.3), **budget)
    assert rep.validation_latencies == [0.05, 0.3]
    local = {lat: c for name, lat, c in seen if name == "NoWideArea"}
    policy = [(lat, c) for name, lat, c in seen if name == "AdaptiveCriticWAC"]
    assert sorted(local) == ([0.05, 0.3] if validation == "relative" else [])
    assert [lat for lat, _ in policy] == [0.05, 0.3, 0.05, 0.3]        # the initial policy, then the step
    init = {lat: c for lat, c in policy[:2]}
    assert not np.allclose(init[0.05], init[0.3])                      # the latency reaches the episodes

    def score(costs):
        return np.mean([np.mean(c / local[lat]) if validation == "relative" else np.mean(c) for lat, c in costs])
    assert rep.curve[0]["validation_cost"] == pytest.approx(score(policy[:2]), rel=1e-12)
    assert rep.curve[1]["step_validation"]["1"] == pytest.approx(score(policy[2:]), rel=1e-12)
    for bad in ((), (0.05, 0.05), (-0.1,), (math.nan,), (True,), 0.05):
        with pytest.raises(ValueError, match="validation_latencies"):
            train(ACDConfig(seed=4), seed=4, cache=SystemCache(), validation_latencies=bad)


class _ConstantSchedule:
    """A latency schedule with one gain at every frame age (the Supervisor's interface)."""

    def __init__(self, alpha):
        self.value = alpha

    def alpha(self, age):
        return self.value

    def certified_range(self):
        return 1.0 if self.value > 0 else -1.0


def test_an_episode_under_a_schedule_is_scaled_by_its_gain():
    """EpisodeTask.schedule: the supervisor scales the critic's signals by the schedule's gain. Known answers: at
    gain 0 the episode is local control alone's (its cost that of NoWideArea on the same disturbance), at gain 1
    the ungoverned episode's, and between them neither."""
    from wadc.control.loop import NoWideArea
    from wadc.control.training import EpisodeTask, heldout_pmu, run_episode_task, sample_disturbances
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=1, learn_online=False))
    ctrl.action.W2 *= 30.0               # a policy that acts (the untrained output layer is near silent)
    d = sample_disturbances(1, 7)[0]
    pmu = heldout_pmu(0.05, 7)
    cache = SystemCache()

    def cost(controller, schedule):
        task = EpisodeTask(d, copy.deepcopy(controller), pmu, 4.0, yardstick=ctrl, learn_cost=True, schedule=schedule)
        return run_episode_task(task, cache).cost
    free, one, zero, half = (cost(ctrl, s) for s in (None, _ConstantSchedule(1.0), _ConstantSchedule(0.0),
                                                      _ConstantSchedule(0.5)))
    local = cost(NoWideArea(), None)
    assert one == free
    assert zero == pytest.approx(local, rel=1e-12)
    assert abs(free - local) > 1e-6 * local                 # the policy acts: the gain has something to scale
    assert abs(half - free) > 1e-9 * local and abs(half - local) > 1e-9 * local


def test_validation_schedule_certifies_each_judged_policy_at_the_validation_latencies(monkeypatch):
    """train(validation_schedule=True): every validation episode runs under the schedule certified for the policy
    it judges, at the validation latencies' delays (and the next frame's), from the certifier itself; held-out
    and training episodes are ungoverned; the report says so. Off (the default): no schedule anywhere."""
    import wadc.control.certify as certify
    made = []
    real = certify.latency_schedule

    def recording(controller, wa, period, label="", delays=None):
        sched = real(controller, wa, period, label, delays)
        made.append((controller, list(delays), sched))
        return sched
    monkeypatch.setattr(certify, "latency_schedule", recording)
    seen = []

    def mapper(fn, tasks, progress=None, context=None):
        seen.extend((t.learn_cost, t.schedule, t.controller) for t in tasks)
        return serial_map(fn, tasks, progress, context)
    budget = dict(n_identify=3, n_iter=1, episodes_per_iter=2, n_eval=1, n_val=1, actor_steps=5, t_end=4.0)
    _, rep = train(ACDConfig(seed=4), seed=4, cache=SystemCache(), mapper=mapper, validation_schedule=True,
                   validation_latencies=(0.05, 0.3), **budget)
    assert rep.validation_schedule is True
    assert len(made) == 2 and all(d == [3, 18] for _, d, _ in made)         # the initial policy, then the step
    assert not np.array_equal(made[0][0].action.W2, made[1][0].action.W2)
    val = [(s, c) for learn, s, c in seen if learn]
    assert val and all(s is not None and s.controller is None and sorted(s.certificates) == [3, 18]
                       for s, _ in val)
    # each validation episode runs under the schedule certified for the policy it runs (its own weights)
    for s, c in val:
        mine = [sched for m, _, sched in made if np.array_equal(m.action.W2, c.action.W2)]
        assert len(mine) == 1 and s is mine[0]
    assert {id(s) for s, _ in val} == {id(sched) for _, _, sched in made}
    assert all(s is None for learn, s, _ in seen if not learn)
    seen.clear()
    made.clear()
    _, rep = train(ACDConfig(seed=4), seed=4, cache=SystemCache(), mapper=mapper, **budget)
    assert rep.validation_schedule is False and not made and all(s is None for _, s, _ in seen)
    with pytest.raises(ValueError, match="validation_schedule"):
        train(ACDConfig(seed=4, learn_online=False), init="zero", prior=object(), seed=4, cache=SystemCache(),
              validation_schedule=True)


def test_critic_check_scores_the_critic_against_realised_returns(monkeypatch):
    """critic_return_check: R^2 of J(s_k) against the discounted return the episode realised from s_k; a critic
    equal to the return scores 1, the returns' mean 0, twice the return 1 - sum(G^2) / sum((G - mean)^2)."""
    from wadc.control import training as T
    assert np.allclose(T.discounted_returns(np.ones(4), 0.5), [1.875, 1.75, 1.5, 1.0])
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=1))
    rng = np.random.default_rng(3)
    n = T.CRITIC_CHECK_TAIL + 70
    rows = []
    for amp in (0.2, 1.0):
        S = rng.normal(size=(n, ctrl.n_s)) * amp
        rows.append((S, rng.normal(size=(n, ctrl.n_u)) * amp * 0.1, S, np.zeros(n)))
    exact = {}
    for S, U, _, pot in rows:
        G = T.discounted_returns(ctrl.utility(S[:, :ctrl.n_x], U, learn=True) + pot, ctrl.config.gamma)
        for k in range(len(S)):
            exact[S[k].tobytes()] = G[k]
    monkeypatch.setattr(AdaptiveCriticWAC, "J", lambda self, s: (np.array([exact[r.tobytes()] for r in s]), None))
    out = T.critic_return_check(ctrl, rows)
    assert out["decisions"] == 2 * 70 and out["r2"] == pytest.approx(1.0) and out["r2_after"] == pytest.approx(1.0)
    assert out["mean_critic_after"] == pytest.approx(out["mean_return_after"])
    G = np.concatenate([[exact[r.tobytes()] for r in S[:70]] for S, *_ in rows])
    monkeypatch.setattr(AdaptiveCriticWAC, "J", lambda self, s: (np.full(len(s), G.mean()), None))
    assert T.critic_return_check(ctrl, rows)["r2"] == pytest.approx(0.0, abs=1e-12)
    monkeypatch.setattr(AdaptiveCriticWAC, "J", lambda self, s: (2 * np.array([exact[r.tobytes()] for r in s]), None))
    assert T.critic_return_check(ctrl, rows)["r2"] == pytest.approx(1 - np.sum(G ** 2) / np.sum((G - G.mean()) ** 2))
    assert T.critic_return_check(ctrl, [r[:] for r in rows if False]) == {}


def test_training_reports_the_critic_check(trained):
    """training.json's critic_check: the kept HDP critic on its own held-out episodes at 50 ms."""
    _, rep = trained
    c = rep.critic_check
    assert set(c) == {"decisions", "r2", "r2_after", "mean_return_after", "mean_critic_after"}
    assert c["decisions"] > 0 and math.isfinite(c["r2"]) and c["mean_return_after"] > 0


def test_response_match_known_answers():
    """response_match: the cosine of the predicted and measured responses and the least-squares gain of the
    predicted on the measured."""
    from wadc.control.training import response_match
    p = np.array([[0.0, 1.0], [2.0, -1.0], [0.5, 0.0]])
    assert response_match(p, p) == pytest.approx((1.0, 1.0))
    assert response_match(p, -p) == pytest.approx((-1.0, -1.0))
    assert response_match(p, 2 * p) == pytest.approx((1.0, 2.0))
    q = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])           # orthogonal to p
    assert response_match(np.array([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]]), q) == pytest.approx((0.0, 0.0))
    assert response_match(p, np.zeros_like(p)) == (0.0, 0.0)
    assert all(math.isnan(v) for v in response_match(np.zeros_like(p), p))


def test_identifier_check_compares_the_identifiers_pulse_response_with_the_plants(monkeypatch):
    """identifier_response_check on known answers: runs whose frames differ by M^(j-1) g(s_k) G u at the j-th
    decision after the pulse, and an identifier x' = M x + g(s) G u (that response, as the difference of its two
    rollouts from s_k) score correlation 1 and gain 1; the identifier with 2 G gain 2; one blind to u
    correlation 0. M rotates, so that a response compared one decision off does not match; g(s) = 1 + s_0^2,
    so that a rollout from another state than the pulse's decision does not either."""
    from wadc.control import training as T
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=1))
    nx, nu = ctrl.n_x, ctrl.n_u
    rng = np.random.default_rng(4)
    G = rng.normal(size=(nx, nu))
    M = 0.95 * np.linalg.qr(rng.normal(size=(nx, nx)))[0]
    n, k = 60, 7                               # decisions per run; the pulse's decision
    amp = T.RESPONSE_CHECK_AMPLITUDE / ctrl.config.u_max
    results = []
    for _ in T.response_check_cases():
        S0 = rng.normal(size=(n, ctrl.n_s))
        results.append(T.EpisodeResult(rows=[(S0, np.zeros((n, nu)), S0, np.zeros(n))]))
        for c in range(nu):
            U = np.zeros((n, nu))
            U[k, c] = amp
            S = S0.copy()
            r = (1 + S0[k, 0] ** 2) * G @ U[k]
            for j in range(k + 1, n):
                S[j, :nx] += r
                r = M @ r
            results.append(T.EpisodeResult(rows=[(S, U, S, np.zeros(n))]))

    def linear(gain):
        return lambda s, u: (s[..., :nx] @ M.T + gain * (1 + s[..., :1] ** 2) * (u @ G.T), None, None)
    monkeypatch.setattr(ctrl, "predict", linear(1.0))
    out = T.identifier_response_check(ctrl, results)
    assert set(out["cases"]) == {name for name, *_ in T.response_check_cases()}
    for case in out["cases"].values():
        assert set(case) == set(ctrl.channels)
        for v in case.values():
            assert v["corr"] == pytest.approx(1.0) and v["gain"] == pytest.approx(1.0)
    assert out["mean_corr"] == pytest.approx(1.0)
    monkeypatch.setattr(ctrl, "predict", linear(2.0))
    assert all(v["gain"] == pytest.approx(2.0) for case in T.identifier_response_check(ctrl, results)["cases"].values()
               for v in case.values())
    monkeypatch.setattr(ctrl, "predict", linear(0.0))
    assert T.identifier_response_check(ctrl, results)["mean_corr"] == 0.0


def test_identifier_check_pulse_runs_differ_by_the_pulse_only():
    """pulse_tasks: per case a reference run and one per channel, the same disturbance and communication; the
    pulse law fires once, at the first decision at or after its time, on its channel."""
    from wadc.control import training as T
    from wadc.measurements.pmu import WideAreaState
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=1))
    tasks = T.pulse_tasks(ctrl)
    assert len(tasks) == len(T.response_check_cases()) * (1 + ctrl.n_u)
    for i in range(len(T.response_check_cases())):
        group = tasks[i * (1 + ctrl.n_u):(i + 1) * (1 + ctrl.n_u)]
        assert len({(repr(t.disturbance), repr(t.pmu), t.t_end) for t in group}) == 1
        assert [t.behaviour.channel for t in group] == [None, *range(ctrl.n_u)]
    law = T.OneDecisionPulse(3, 1, 0.01, 4.0)
    st = lambda t: WideAreaState(t=t, timestamp=t, x_G=np.zeros(4), x_w=np.zeros(2), raw={})
    outs = [law.act(st(t)) for t in (3.95, 4.0, 4.05, 4.1)]
    assert [list(o) for o in outs] == [[0, 0, 0], [0, 0.01, 0], [0, 0, 0], [0, 0, 0]]


def test_training_reports_the_identifier_check(trained):
    """training.json's identifier_check: the kept identifier's pulse responses, every case and channel."""
    _, rep = trained
    c = rep.identifier_check
    from wadc.control.training import response_check_cases
    assert c["amplitude"] == 0.01 and set(c["cases"]) == {name for name, *_ in response_check_cases()}
    assert all(math.isfinite(v["corr"]) for case in c["cases"].values() for v in case.values())
    assert -1.0 <= c["mean_corr"] <= 1.0


def test_row_weights_count_each_episode_alike():
    """actor_weighting="episode": a decision's weight is 1 / its episode's mean learning stage cost, normalised
    to a mean of 1; an episode 100x as costly gets 1/100 of the weight per decision."""
    from wadc.control.training import row_weights
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=1))
    rng = np.random.default_rng(0)

    def episode(n, amp):
        S = rng.normal(size=(n, ctrl.n_s)) * amp
        return (S, rng.normal(size=(n, ctrl.n_u)) * amp, S, np.zeros(n))
    small, big = episode(30, 0.01), episode(10, 0.1)
    w = row_weights(ctrl, [small, big])
    assert w.shape == (40,) and w.mean() == pytest.approx(1.0)
    assert np.all(w[:30] == w[0]) and np.all(w[30:] == w[30])
    c = [np.mean(ctrl.utility(e[0][:, :ctrl.n_x], e[1], learn=True)) for e in (small, big)]
    assert w[0] / w[30] == pytest.approx(c[1] / c[0], rel=1e-12) and c[1] / c[0] > 50
    silent = (small[0] * 0, small[1] * 0, small[2], np.zeros(30))          # floored, not infinite
    w = row_weights(ctrl, [silent, small, big])
    assert np.all(np.isfinite(w)) and w[0] / w[30] == pytest.approx(1e3, rel=1e-9)


def test_episode_weighting_reaches_the_actor_step(monkeypatch):
    """train(actor_weighting="episode") passes each sampled row's weight (row_weights of the recent episodes)
    to the rollout gradient; "uniform" passes none. The weights change the step."""
    seen = []
    original = AdaptiveCriticWAC.rollout_gradient

    def recording(self, S, horizon, anchor=None, rho=0.0, weights=None, tail_critics=None):
        out = original(self, S, horizon, anchor, rho, weights, tail_critics)
        seen.append((None if weights is None else np.array(weights), len(S), out[1]))
        return out
    monkeypatch.setattr(AdaptiveCriticWAC, "rollout_gradient", recording)
    budget = dict(n_identify=3, n_iter=1, episodes_per_iter=3, n_eval=1, n_val=1, actor_steps=3, t_end=4.0)
    runs = {}
    for weighting in ("uniform", "episode"):
        seen.clear()
        _, rep = train(ACDConfig(seed=4), seed=4, cache=SystemCache(), actor_weighting=weighting, **budget)
        # the model's objective on all the iteration's rows before and after the step, the 3 actor steps between
        assert rep.actor_weighting == weighting and len(seen) == 2 + 3
        assert rep.curve[1]["model_objective"] == [seen[0][2], seen[-1][2]]
        assert seen[0][1] == seen[-1][1] and all(n == min(256, seen[0][1]) for _, n, _ in seen[1:-1])
        runs[weighting] = (rep.curve[1]["step_validation"]["1"], [w for w, _, _ in seen])
    assert all(w is None for w in runs["uniform"][1])
    ws = runs["episode"][1]
    assert all(w is not None and np.all(w > 0) and w.std() > 0.1 for w in ws)
    # the same data, critic and samples in both: the step tried differs only through the weights
    assert runs["uniform"][0] != pytest.approx(runs["episode"][0], rel=1e-6)
    with pytest.raises(ValueError, match="actor_weighting"):
        train(ACDConfig(seed=4), seed=4, cache=SystemCache(), actor_weighting="amplitude")


def test_heldout_ratio_is_the_mean_of_per_episode_ratios_to_local_control():
    held = []

    def mapper(fn, tasks, progress=None, context=None):
        out = serial_map(fn, tasks, progress, context)
        if tasks and tasks[0].yardstick is not None and not tasks[0].learn_cost and tasks[0].pmu.latency == 0.05:
            held.append((type(tasks[0].controller).__name__, np.array([r.cost for r in out])))
        return out
    budget = dict(n_identify=3, n_iter=1, episodes_per_iter=2, n_eval=3, n_val=1, actor_steps=5, t_end=4.0)
    _, rep = train(ACDConfig(seed=4), seed=4, cache=SystemCache(), mapper=mapper, **budget)
    init = next(c for n, c in held if n == "AdaptiveCriticWAC")
    local = next(c for n, c in held if n == "NoWideArea")
    trained = [c for n, c in held if n == "AdaptiveCriticWAC"][-1]
    ratios = init / local
    assert ratios.std() > 0.02 and not np.isclose(np.mean(ratios), init.mean() / local.mean(), rtol=1e-3)
    assert rep.heldout_ratio_init == pytest.approx(np.mean(ratios), rel=1e-12)
    assert rep.heldout_ratio_trained == pytest.approx(np.mean(trained / local), rel=1e-12)
    assert rep.heldout_cost_trained == pytest.approx(trained.mean(), rel=1e-12)


def test_heldout_cost_scores_any_controller_on_the_training_yardstick(trained):
    """training.heldout_cost re-runs train()'s held-out yardstick (same disturbances, communication, stage
    cost) for any controller: for the initial weights and PSS alone it gives the report's numbers, at 50 ms
    and at a report latency."""
    from wadc.control.loop import NoWideArea
    from wadc.control.training import heldout_cost
    ctrl, rep = trained
    cache = SystemCache()
    kw = dict(seed=0, n_eval=TINY["n_eval"], t_end=TINY["t_end"], cache=cache)          # the fixture's seed
    assert heldout_cost(rep.initial, ctrl, **kw) == pytest.approx(rep.heldout_cost_init, rel=1e-12)
    assert heldout_cost(NoWideArea(), ctrl, **kw) == pytest.approx(rep.heldout_cost_none, rel=1e-12)
    assert heldout_cost(ctrl, ctrl, **kw) == pytest.approx(rep.heldout_cost_trained, rel=1e-12)
    assert heldout_cost(rep.initial, ctrl, latency=0.15, **kw) == pytest.approx(
        rep.heldout_cost_init_latency["0.15"], rel=1e-12)


def test_heldout_cost_counts_a_diverged_episode_as_infinite(trained):
    """A controller that loses one held-out disturbance must not score better for it (the mean over the
    episodes left would drop the hardest one)."""
    from wadc.control.training import EpisodeResult, heldout_cost, serial_map
    ctrl, rep = trained

    def one_diverges(fn, tasks, context=None):
        out = list(serial_map(fn, tasks, context=context))
        return [EpisodeResult(skipped="diverged")] + out[1:]
    kw = dict(seed=0, n_eval=TINY["n_eval"], t_end=TINY["t_end"], cache=SystemCache())
    assert heldout_cost(ctrl, ctrl, mapper=one_diverges, **kw) == math.inf
    assert np.isfinite(heldout_cost(ctrl, ctrl, **kw))


def test_learning_weight_above_the_objectives_is_refused():
    with pytest.raises(ValueError, match="R_train = 0.0125 is above R = 0.01"):
        ACDConfig(R=0.01).validate()
    ACDConfig(R=0.01, R_train=0.0025).validate()
    ACDConfig(R=0.01, R_train=None).validate()


class _ConstantLabels:
    """A labelling law that always asks for the same signals and remembers what the plant got."""

    def __init__(self, channels, u):
        self.channels, self.u, self.got = list(channels), np.asarray(u, dtype=float), []

    def act(self, state):
        return self.u

    def applied(self, u):
        self.got.append(np.array(u))


def test_dagger_labels_record_the_behaviour_while_the_policy_acts(trained):
    """labels=True (the DAgger rounds of the LQG warm start): the plant gets the critic's own decisions,
    the record the labelling law's, and the labelling law is told what the plant got."""
    from wadc.control.training import EpisodeTask, run_episode_task
    from wadc.measurements.pmu import PMUConfig
    from wadc.sim.simulator import Simulator
    from wadc.control.loop import run_closed_loop, Supervisor
    ctrl, _ = trained
    d = sample_disturbances(1, 5)[0]
    const = 0.03 * np.array([1, -1, 1, -1, 1, -1], dtype=float)
    cache = SystemCache()
    labelled = run_episode_task(EpisodeTask(d, copy.deepcopy(ctrl), PMUConfig(latency=0.05, seed=1), 3.0,
                                            record=True, behaviour=_ConstantLabels(ctrl.channels, const),
                                            labels=True), cache)
    U = np.concatenate([r[1] for r in labelled.rows])
    assert np.allclose(U, const / ctrl.config.u_max)
    # the policy's own decisions reached the plant: the taps of the recorded states are not the labels
    S = np.concatenate([r[0] for r in labelled.rows])
    taps = S[:, 2 * ctrl.n_x:2 * ctrl.n_x + ctrl.n_u]
    assert not np.allclose(taps[1:], const / ctrl.config.u_max)
    c = copy.deepcopy(ctrl)
    c.learning, c.record = False, []
    c.behaviour, c.behaviour_labels = _ConstantLabels(ctrl.channels, const), True
    sim = Simulator(cache.get(d.wind, d.load), step=1 / 240)
    sim.add(*d.events())
    log = run_closed_loop(sim, c, 3.0, pmu=PMUConfig(latency=0.05, seed=1), supervisor=Supervisor(stale_after=1.0, harm=None))
    got = np.array(c.behaviour.got)
    assert len(got) == c.decisions and np.abs(got).max() > 0
    S = np.array([r[0] for r in c.record if r is not None])        # the next state's newest tap: the decision
    assert np.allclose(got[:-1] / c.config.u_max, S[1:, 2 * c.n_x:2 * c.n_x + c.n_u], atol=1e-12)
    assert np.allclose(log.u_applied[-1], got[-1], atol=1e-12) and not np.allclose(log.u_applied[-1], const)


def test_held_lqg_remembers_the_held_decisions():
    """HeldLQG decides at the critic's instants only: its memory of the inputs applied (what the LQG
    predicts over the latency with) holds the held decision on the frames in between, and what the plant
    got when it only labels."""
    from wadc.control.lqr import design_lqg
    from wadc.control.training import HeldLQG
    from wadc.measurements.pmu import PMUConfig
    design = design_lqg(SystemCache().get(12.0, 1.0), PMUConfig(latency=0.05))
    law = HeldLQG(design)
    rng = np.random.default_rng(0)
    outs = []
    for k in (3, 6, 9):
        t = k / 60
        outs.append(law.act(WideAreaState(t, t - 0.05, 1e-3 * rng.normal(size=4), np.array([1e-3, 0.0]), {})))
    assert np.abs(outs[0]).max() > 0
    assert np.array_equal(law.inner.u_hist[7], outs[1]) and np.array_equal(law.inner.u_hist[8], outs[1])
    law.applied(np.full(6, 0.01))
    assert np.array_equal(law.inner.u_hist[9], np.full(6, 0.01))


def test_the_warm_start_imitates_the_teacher_with_the_configured_gains(monkeypatch):
    """ACDConfig.teacher_K_G / teacher_K_P reach the law pre-training imitates (and reports as the teacher)."""
    import wadc.control.training as training
    made = []
    real = training.TeacherLaw.from_config

    def recording(*args, **kw):
        made.append(real(*args, **kw))
        return made[-1]
    monkeypatch.setattr(training.TeacherLaw, "from_config", recording)
    budget = dict(n_identify=2, n_iter=0, episodes_per_iter=1, n_eval=1, n_val=1, t_end=3.0)
    training.train(ACDConfig(seed=3, teacher_K_G=15.0, teacher_K_P=5.0), seed=3, cache=SystemCache(), **budget)
    assert [(t.K_G, t.K_P) for t in made] == [(15.0, 5.0)]


def test_lqg_warm_start_imitates_the_lqg_and_counts_its_episodes(monkeypatch):
    """init 'lqg': the action network imitates the LQG (designed at the decision rate) along episodes it
    drives plus DAgger rounds; its initial weights damp (held-out cost below PSS alone's), the report names
    the LQG as teacher, and the imitation episodes are part of the budget. Bad settings are refused."""
    import wadc.control.training as training
    seen = _count_episodes(monkeypatch)
    budget = dict(n_identify=4, n_iter=0, episodes_per_iter=1, n_eval=2, n_val=1, t_end=4.0, n_imitate=4, dagger=1)
    ctrl, rep = training.train(ACDConfig(seed=3), init="lqg", seed=3, cache=SystemCache(), **budget)
    assert rep.init == "lqg" and rep.teacher_law == "lqg"
    assert rep.heldout_cost_init < 0.9 * rep.heldout_cost_none
    assert rep.heldout_cost_teacher < rep.heldout_cost_none
    held_out = 5 * budget["n_eval"] * budget["t_end"]      # initial, teacher, PSS alone, final, the critic check
    held_out += len(training.REPORT_LATENCIES) * 2 * min(budget["n_eval"], training.LATENCY_EPISODES) * budget["t_end"]
    # and the identifier check's pulse runs (their own length)
    held_out += sum(t.t_end for t in training.pulse_tasks(AdaptiveCriticWAC(ACDConfig(seed=3))))
    assert sum(seen) - held_out == pytest.approx(training.pretraining_simulated_seconds(**budget))
    with pytest.raises(ValueError, match="n_imitate"):
        train(ACDConfig(seed=3), init="lqg", seed=3, n_imitate=0)
    with pytest.raises(ValueError, match="same channels"):
        train(ACDConfig(seed=3, wind=False), init="lqg", seed=3, n_identify=1, n_imitate=1, n_iter=0, n_eval=1,
              n_val=1, t_end=1.0)


def test_learning_weight_is_separate_from_the_objective_and_older_files_learn_on_r(tmp_path):
    """R_train: what the critic learns from (critic targets, action gradients, validation); the objective
    and held-out yardstick stay on R. Files saved before the field learn on R (R_train None); bad values
    are named."""
    from dataclasses import replace
    from wadc.io.weights import load_weights, save_weights
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=3, R=0.05, R_train=0.0125))
    xs, us = np.zeros((1, ctrl.n_x)), np.full((1, ctrl.n_u), 0.5)
    assert ctrl.utility(xs, us)[0] == pytest.approx(0.05 * ctrl.n_u * 0.25)
    assert ctrl.utility(xs, us, learn=True)[0] == pytest.approx(0.0125 * ctrl.n_u * 0.25)
    assert np.allclose(ctrl.utility_grads(xs, us)[1], 2 * 0.0125 * us)
    path = ctrl.save(tmp_path / "w.npz")
    w = load_weights(path)
    assert w.config["R_train"] == 0.0125 and AdaptiveCriticWAC.load(path).R_learn == 0.0125
    save_weights(tmp_path / "none.npz", replace(w, config={**w.config, "R_train": None}))
    assert AdaptiveCriticWAC.load(tmp_path / "none.npz").R_learn == 0.05
    save_weights(tmp_path / "old.npz", replace(w, config={k: v for k, v in w.config.items() if k != "R_train"}))
    legacy = AdaptiveCriticWAC.load(tmp_path / "old.npz")
    assert legacy.config.R_train is None and legacy.R_learn == legacy.config.R == 0.05
    save_weights(tmp_path / "bad.npz", replace(w, config={**w.config, "R_train": -1.0}))
    with pytest.raises(WeightsError, match="bad.npz.*R_train must be positive"):
        AdaptiveCriticWAC.load(tmp_path / "bad.npz")


def test_validation_is_scored_on_the_learning_weight_and_the_heldout_yardstick_on_r(trained):
    """EpisodeTask(learn_cost=True), the validation that accepts a step, scores with R_learn; the held-out
    yardstick with R: the same run's two costs differ by exactly (R - R_train) x the control energy."""
    from wadc.control.training import EpisodeTask, run_episode_task
    from wadc.measurements.pmu import PMUConfig
    ctrl, _ = trained
    d = sample_disturbances(1, 5)[0]
    cache = SystemCache()
    runs = {}
    for learn in (False, True):
        runs[learn] = run_episode_task(EpisodeTask(d, copy.deepcopy(ctrl), PMUConfig(latency=0.05, seed=1), 3.0,
                                                   yardstick=ctrl, learn_cost=learn), cache).cost
    zero = copy.deepcopy(ctrl)
    zero.config.R, zero.config.R_train = 1e-12, None
    speed = run_episode_task(EpisodeTask(d, copy.deepcopy(ctrl), PMUConfig(latency=0.05, seed=1), 3.0,
                                         yardstick=zero), cache).cost
    effort = (runs[False] - speed) / ctrl.config.R
    assert effort > 0
    assert runs[True] == pytest.approx(speed + ctrl.R_learn * effort, rel=1e-6)
    assert ctrl.R_learn < ctrl.config.R and runs[True] < runs[False]


def _episodes(ctrl, lengths, rng):
    rows = []
    for n in lengths:
        S = rng.normal(0, 0.5, (n + 1, ctrl.n_s))
        rows.append((S[:-1], rng.normal(0, 0.5, (n, ctrl.n_u)), S[1:], None))
    return rows


def test_identifier_rollout_loss_gradient_matches_finite_differences():
    """The multi-step identifier loss (id_horizon) and its gradient through the rollout; at H = 1 it is the
    one-step MSE of today's fit, and the windows never run across an episode's boundary."""
    from wadc.control.training import identifier_windows
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=1))
    ctrl.identifier.W2 *= 30.0          # the default 0.01 output scale would make every step almost linear
    rng = np.random.default_rng(3)
    rows = _episodes(ctrl, (7, 12), rng)
    S0, U, X, M = identifier_windows(rows, 4, ctrl.n_x)
    assert len(S0) == 19 and M.sum() == sum(min(4, n - i) for n in (7, 12) for i in range(n))
    # the window starting at the first episode's last decision: its frame next, then masked
    assert np.array_equal(X[6, 0], rows[0][2][-1, :ctrl.n_x]) and M[6].tolist() == [1, 0, 0, 0]
    assert np.array_equal(X[7, 0], rows[1][2][0, :ctrl.n_x])        # the second episode starts afresh
    loss, grads = ctrl.identifier_rollout(S0, U, X, M)
    for name in ("W1", "b1", "W2", "b2"):
        P = getattr(ctrl.identifier, name)
        for i in rng.choice(P.size, min(P.size, 10), replace=False):
            old = P.flat[i]
            P.flat[i] = old + 1e-6
            fp = ctrl.identifier_rollout(S0, U, X, M, grads=False)[0]
            P.flat[i] = old - 1e-6
            fm = ctrl.identifier_rollout(S0, U, X, M, grads=False)[0]
            P.flat[i] = old
            # central differences at 1e-6 on an O(1) loss: about 1e-9 of truncation and rounding
            assert grads[name].flat[i] == pytest.approx((fp - fm) / 2e-6, abs=1e-7, rel=1e-5), name
    S = np.concatenate([r[0] for r in rows])
    one = np.mean((ctrl.predict(S, np.concatenate([r[1] for r in rows]))[0]
                   - np.concatenate([r[2] for r in rows])[:, :ctrl.n_x]) ** 2)
    assert ctrl.identifier_rollout(*identifier_windows(rows, 1, ctrl.n_x), grads=False)[0] == pytest.approx(one,
                                                                                                           rel=1e-12)


def test_identifier_horizon_is_validated_and_older_files_fit_one_step(tmp_path):
    from dataclasses import replace
    from wadc.io.weights import load_weights, save_weights
    for bad in (0, 2.0, True, 51):      # a float or a bool failed later, inside the windows; 51 past the cap
        with pytest.raises(ValueError, match="id_horizon"):
            AdaptiveCriticWAC(ACDConfig(id_horizon=bad))
    with pytest.raises(ValueError, match="u_taps"):
        AdaptiveCriticWAC(ACDConfig(u_taps=6.0))
    AdaptiveCriticWAC(ACDConfig(id_horizon=np.int64(8)))
    path = AdaptiveCriticWAC(ACDConfig(seed=3, id_horizon=6)).save(tmp_path / "w.npz")
    w = load_weights(path)
    assert AdaptiveCriticWAC.load(path).config.id_horizon == 6
    save_weights(tmp_path / "old.npz", replace(w, config={k: v for k, v in w.config.items() if k != "id_horizon"}))
    assert AdaptiveCriticWAC.load(tmp_path / "old.npz").config.id_horizon == 1


def _linear_episodes(ctrl, n_ep, n, rng, noise):
    """Rows of a known linear plant in the critic's information state: two lightly damped modes (poles
    0.97 e^{+-0.2j}, 0.95 e^{+-0.45j} per decision) seen in every channel, driven by the action two decisions
    late, the frames with white measurement noise; held random actions."""
    nx, nu, L = ctrl.n_x, ctrl.n_u, ctrl.config.u_taps
    A = np.zeros((4, 4))
    for i, (t, r) in enumerate(((0.2, 0.97), (0.45, 0.95))):
        A[2 * i:2 * i + 2, 2 * i:2 * i + 2] = r * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    C = 0.3 * np.random.default_rng(0).normal(0, 1, (nx, 4))
    B = np.random.default_rng(1).normal(0, 0.3, (4, nu))
    rows = []
    for _ in range(n_ep):
        z, us, xs = rng.normal(0, 1, 4), np.zeros((n + L + 2, nu)), []
        for k in range(n + 1):
            us[k + L + 1] = rng.choice([-0.5, 0.5], nu) if rng.random() < 0.3 else us[k + L]
            xs.append(C @ z + rng.normal(0, noise, nx))
            z = A @ z + B @ us[k + L - 1]
        S = np.array([np.concatenate([xs[k], xs[k - 1] if k else np.zeros(nx), us[k + L:k:-1].ravel(), [0.5]])
                      for k in range(n + 1)])
        U = us[L + 1:L + 1 + n]
        rows.append((S[:-1], U, S[1:], None))
    return rows


def test_a_multi_step_fit_predicts_a_known_linear_plant_further_ahead_than_the_one_step_fit():
    """From the same one-step fit, 40 more epochs on the 8-step loss (id_horizon = 8) against 40 more
    one-step epochs: the held-out 8-step RMSE is lower. Noisy frames make the one-step fit's errors compound
    (measured 0.82-0.90x over seven data seeds, the audit's seed 6 at 0.897x; the bound 0.93 is the fixed data
    seed's 0.85x plus a margin for other numpy builds, not a seed sweep)."""
    from wadc.control.acd import Adam
    from wadc.control.training import fit, fit_identifier_rollout, identifier_windows, kstep_rmse
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=0))
    rng = np.random.default_rng(5)
    train_rows, test_rows = _linear_episodes(ctrl, 12, 120, rng, 0.15), _linear_episodes(ctrl, 6, 120, rng, 0.15)
    nx = ctrl.n_x
    S, U, S1 = (np.concatenate(c) for c in list(zip(*train_rows))[:3])
    fit(ctrl.identifier, np.hstack([S, U]), S1[:, :nx] - S[:, :nx], 40, 3e-3, 0, opt=Adam(ctrl.identifier, 3e-3))
    one = copy.deepcopy(ctrl)
    fit(one.identifier, np.hstack([S, U]), S1[:, :nx] - S[:, :nx], 40, 3e-3, 1, opt=Adam(one.identifier, 3e-3))
    fit_identifier_rollout(ctrl, identifier_windows(train_rows, 8, nx), 40, 1, Adam(ctrl.identifier, 3e-3))
    multi, persist = kstep_rmse(ctrl, test_rows, 8)
    single = kstep_rmse(one, test_rows, 8)[0]
    assert single[-1] < 0.3 * persist[-1]          # both fits model the plant; the comparison is on their errors
    assert multi[-1] < 0.93 * single[-1]


def test_training_draws_latency_up_to_max_latency(monkeypatch):
    """train(max_latency=...) is the top of the training episodes' latency draw (sample_comms)."""
    from wadc.control import training as T
    rng = np.random.default_rng(3)
    for top in (0.05, 0.55):
        drawn = [T.sample_comms(rng, top).latency for _ in range(200)]
        assert max(drawn) <= top and max(drawn) > 0.95 * top and min(drawn) < 0.05 * top
    asked = []
    real = T.sample_comms
    monkeypatch.setattr(T, "sample_comms", lambda r, top=T.TRAIN_MAX_LATENCY: asked.append(top) or real(r, top))
    budget = dict(n_identify=2, n_iter=0, episodes_per_iter=1, n_eval=1, n_val=1, actor_steps=1, t_end=2.0)
    train(ACDConfig(seed=1), seed=1, cache=SystemCache(), max_latency=0.4, **budget)   # not the default: it is passed on
    assert asked and set(asked) == {0.4}
    asked.clear()
    train(ACDConfig(seed=1), seed=1, cache=SystemCache(), **budget)
    assert set(asked) == {0.55}                     # the default: 0-550 ms (0-300 ms until session 14)
    with pytest.raises(ValueError, match="max_latency"):
        train(ACDConfig(seed=1), seed=1, cache=SystemCache(), max_latency=-0.1, **budget)


def test_aligned_identifier_gradients_match_finite_differences():
    """id_align: the aligned identifier's input gradient, weight gradients and input Jacobian against central
    differences, at frame ages on and between whole decisions and past the taps (the age entry excepted: its
    derivative through the alignment is left out by design)."""
    from wadc.control.acd import AGE_SCALE
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=1, id_align=6, learn_online=False))
    I = ctrl.identifier
    rng = np.random.default_rng(0)
    I.Lam[...] = rng.normal(size=I.Lam.shape) * 0.3
    I.W2[...] = rng.normal(size=I.W2.shape) * 0.3
    z = rng.normal(size=(5, ctrl.n_s + ctrl.n_u))
    z[:, ctrl.n_s - 1] = np.array([0.0, 0.05, 0.13, 0.31, 0.58]) / AGE_SCALE
    dy = rng.normal(size=(5, ctrl.n_x))
    _, hh = I.forward(z)
    g = I.input_grad(hh, dy)
    eps = 1e-6
    for i in range(z.shape[1]):
        if i == ctrl.n_s - 1:
            continue
        zp, zm = z.copy(), z.copy()
        zp[:, i] += eps
        zm[:, i] -= eps
        num = np.sum(dy * (I.forward(zp)[0] - I.forward(zm)[0]), axis=1) / (2 * eps)
        assert np.allclose(num, g[:, i], atol=1e-7)
    grads = I.param_grads(z, hh, dy)
    for k in I.PARAMS:
        W = getattr(I, k).reshape(-1)
        for j in range(0, W.size, max(1, W.size // 25)):
            o = W[j]
            W[j] = o + eps
            yp = I.forward(z)[0]
            W[j] = o - eps
            ym = I.forward(z)[0]
            W[j] = o
            assert np.sum(dy * (yp - ym)) / (2 * eps) == pytest.approx(grads[k].reshape(-1)[j], abs=1e-7)
    assert np.allclose(np.einsum("bi,bij->bj", dy, I.input_jacobian(hh)), g, atol=1e-12)


def test_aligned_identifier_feeds_the_decision_the_plant_got():
    """The aligned input a_0 is the decision applied over the frame interval the identifier predicts: u_k for a
    fresh frame, the previous decision for a frame one decision old, a mix in between, 0 once it has left the
    taps; a_1 the one before."""
    from wadc.control.acd import AGE_SCALE
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=1, id_align=2, learn_online=False))
    nx, nu, ns, L = ctrl.n_x, ctrl.n_u, ctrl.n_s, ctrl.config.u_taps
    z = np.zeros((4, ns + nu))
    z[:, ns:] = 1.0                                   # u_k
    for i in range(L):                                # tap i: u_{k-1-i}
        z[:, 2 * nx + i * nu:2 * nx + (i + 1) * nu] = i + 2.0
    T = ctrl.step_s
    z[:, ns - 1] = np.array([0.0, T, 4 / 3 * T, L * T]) / AGE_SCALE
    F = ctrl.identifier.features(z)[0]
    a0, a1 = F[:, 2 * nx], F[:, 2 * nx + nu]
    assert list(a0) == pytest.approx([1.0, 2.0, 7 / 3, L + 1.0])
    assert list(a1) == pytest.approx([2.0, 3.0, 10 / 3, 0.0])
    assert np.array_equal(F[:, :2 * nx], z[:, :2 * nx])


def test_aligned_identifier_controller_decides_saves_and_loads(tmp_path):
    """A critic with id_align decides (compiled) as its numpy policy does, saves its linear part and loads it back;
    learning online it moves the linear part; bad id_align values are refused with the field named."""
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=2, id_align=3, learn_online=False))
    rng = np.random.default_rng(1)
    ctrl.identifier.Lam[...] = rng.normal(size=ctrl.identifier.Lam.shape) * 0.1
    ctrl.action.W2[...] = rng.normal(size=ctrl.action.W2.shape) * 0.3
    ref = copy.deepcopy(ctrl)
    for k in range(12):
        st = WideAreaState(k / 60, k / 60 - 0.1, rng.normal(size=4) * 2e-3, rng.normal(size=2) * 2e-3, {})
        before = ctrl.s.copy()
        u = ctrl.act(st)
        if k % ctrl.config.decide_every == 0:
            s = ctrl.info_state(ctrl.scale_x(st), before, ref.last_u, st.age)
            assert np.allclose(u, ref.policy(s[None])[0][0] * ctrl.config.u_max, rtol=0, atol=1e-14)
            ref.last_u = u / ctrl.config.u_max
    ctrl.save(tmp_path / "al.npz", label="wac")
    back = AdaptiveCriticWAC.load(tmp_path / "al.npz")
    assert back.config.id_align == 3
    assert np.array_equal(back.identifier.Lam, ctrl.identifier.Lam)
    assert set(back.state_dict()) == set(ctrl.state_dict()) and "identifier.Lam" in ctrl.state_dict()
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="id_align"):
            ACDConfig(id_align=bad, learn_online=False).validate()
    online = AdaptiveCriticWAC(ACDConfig(seed=2, id_align=3))
    online.load_state(ctrl.state_dict())
    before = online.identifier.Lam.copy()
    for k in range(12):
        online.act(WideAreaState(k / 60, k / 60 - 0.1, rng.normal(size=4) * 2e-3, rng.normal(size=2) * 2e-3, {}))
    assert online.decisions == 4 and online.skipped_updates == 0
    assert np.abs(online.identifier.Lam - before).max() > 1e-8


def test_aligned_identifier_learns_what_the_actions_do():
    """identifier_check after a small training: the plain identifier's pulse responses are uncorrelated with the
    plant's, the aligned one's are (session 18 on the full budget: -0.02 / 0.08 / -0.01 against 0.67-0.78; here,
    4 identification episodes: about -0.05 against 0.45)."""
    out = {}
    for al in (0, 6):
        _, rep = train(ACDConfig(seed=3, id_align=al, learn_online=False), seed=3, cache=SystemCache(),
                       n_identify=4, n_iter=1, episodes_per_iter=2, n_eval=2, n_val=1, actor_steps=2)
        out[al] = rep.identifier_check["mean_corr"]
    assert out[6] > 0.3 and out[6] > out[0] + 0.3


def test_weighted_fit_and_the_relative_critic_weights():
    """fit(weights=...): all ones is the unweighted fit bit for bit; rows of weight 0 do not count (their targets
    can be anything). critic_fit_weights: 1 / (max(target, 0) + 1)^2."""
    from wadc.control.training import critic_fit_weights, fit
    rng = np.random.default_rng(0)
    X, Y = rng.normal(size=(300, 5)), rng.normal(size=(300, 2))

    def fitted(weights, targets):
        net = MLP(5, 7, 2, np.random.default_rng(1))
        fit(net, X, targets, 3, 1e-2, 4, batch=64, weights=weights)
        return np.concatenate([getattr(net, k).ravel() for k in MLP.PARAMS])
    plain = MLP(5, 7, 2, np.random.default_rng(1))
    fit(plain, X, Y, 3, 1e-2, 4, batch=64)
    assert np.array_equal(fitted(np.ones(300), Y), np.concatenate([getattr(plain, k).ravel() for k in MLP.PARAMS]))
    w = (np.arange(300) % 3 != 0).astype(float)
    Y2 = Y.copy()
    Y2[w == 0] = 1e6
    assert np.array_equal(fitted(w, Y), fitted(w, Y2))
    assert not np.array_equal(fitted(np.ones(300), Y), fitted(np.ones(300), Y2))
    assert critic_fit_weights(np.array([-2.0, 0.0, 1.0, 9.0])) == pytest.approx([1.0, 1.0, 0.25, 0.01])


def test_relative_critic_fit_is_an_hdp_option_that_changes_the_critic():
    """train(critic_fit="relative"): reported, refused for DHP and for unknown values, and the critic it keeps
    differs from the squared fit's on the same seed."""
    budget = dict(n_identify=2, n_iter=1, episodes_per_iter=2, n_eval=1, n_val=1, t_end=2.0, actor_steps=1)
    sq, rep_sq = train(ACDConfig(seed=3), seed=3, cache=SystemCache(), **budget)
    rel, rep_rel = train(ACDConfig(seed=3), seed=3, cache=SystemCache(), critic_fit="relative", **budget)
    assert rep_sq.critic_fit == "squared" and rep_rel.critic_fit == "relative"
    assert not np.array_equal(sq.critic.W2, rel.critic.W2)
    assert np.array_equal(sq.identifier.W1, rel.identifier.W1)        # the identifier's fit comes before
    with pytest.raises(ValueError, match="critic_fit"):
        train(ACDConfig(seed=3), seed=3, critic_fit="huber", **budget)
    with pytest.raises(ValueError, match="HDP"):
        train(ACDConfig(seed=3, mode="dhp"), seed=3, critic_fit="relative", **budget)


def test_identifier_check_faults_a_bus_the_training_faults():
    """The check's mid-transient case faults bus 8 when training faults it, else training's first bus (a case
    without a bus 8 must not fail at the end of its training)."""
    from wadc.control.training import response_check_cases
    _, rep = train(ACDConfig(seed=1), seed=1, cache=SystemCache(), buses=(7,), n_identify=2, n_iter=0,
                   episodes_per_iter=1, n_eval=1, n_val=1, t_end=2.0)
    assert set(rep.identifier_check["cases"]) == {name for name, *_ in response_check_cases(7)}
    assert "0.4 s after a bus-7 fault" in rep.identifier_check["cases"]
