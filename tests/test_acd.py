"""The adaptive-critic controller: gradients, weights files, identification and pre-training (issue 4)."""

import numpy as np
import pytest

from wadc.control.acd import MLP, N_U, N_X, ACDConfig, AdaptiveCriticWAC
from wadc.control.training import SystemCache, sample_disturbances, train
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


@pytest.mark.parametrize("shape", [(24, 35, 6), (12, 25, 6)])   # identifier; action and critic (Table I)
def test_network_gradients_match_finite_differences(shape):
    rng = np.random.default_rng(0)
    net = MLP(*shape, rng, out_scale=1.0)
    x = rng.normal(size=shape[0])
    dy = rng.normal(size=shape[2])
    y, h = net.forward(x)
    grads = net.param_grads(x, h, dy)
    for name in ("W1", "b1", "W2", "b2"):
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


@pytest.mark.parametrize("mode", ["hdp", "dhp"])
def test_action_gradient_through_the_identifier(mode):
    """dJ/du = dc/du + gamma (dxhat/du)' dJ/dx(t+1), checked against finite differences of the chain."""
    ctrl = AdaptiveCriticWAC(ACDConfig(mode=mode, seed=1))
    for net in (ctrl.identifier, ctrl.critic):
        net.W2 *= 30.0
    rng = np.random.default_rng(2)
    x0, xm1, um1 = rng.normal(size=N_X) * 0.5, rng.normal(size=N_X) * 0.5, rng.normal(size=N_U) * 0.3
    u0 = rng.normal(size=N_U) * 0.3
    g = ctrl.config.gamma

    def total(u):
        xhat, _, _ = ctrl.predict(x0, xm1, u, um1)
        if mode == "hdp":
            return ctrl.utility(x0, u) + g * ctrl.J(np.concatenate([xhat, x0]))[0]
        # DHP: linearised cost-to-go along the costate at the predicted point
        lam, _ = ctrl.J(np.concatenate([xhat, x0]))
        return ctrl.utility(x0, u) + g * float(lam @ xhat)

    xhat, hm, z = ctrl.predict(x0, xm1, u0, um1)
    dxhat_du = ctrl.identifier.input_jacobian(hm)[:, 2 * N_X:2 * N_X + N_U]
    _, dc_du = ctrl.utility_grads(x0, u0)
    s1 = np.concatenate([xhat, x0])
    if mode == "hdp":
        _, hc = ctrl.J(s1)
        analytic = dc_du + g * dxhat_du.T @ ctrl.critic.input_grad(hc, np.ones(N_U))[:N_X]
        assert np.allclose(analytic, _fd(total, u0), atol=1e-6)
    else:
        lam, _ = ctrl.J(s1)
        analytic = dc_du + g * dxhat_du.T @ lam
        # the costate held fixed (as DHP does): derivative of c + gamma lam . xhat(u)
        held = lambda u: ctrl.utility(x0, u) + g * float(lam @ ctrl.predict(x0, xm1, u, um1)[0])  # noqa: E731
        assert np.allclose(analytic, _fd(held, u0), atol=1e-6)


def test_weights_round_trip_and_validation(tmp_path):
    ctrl = AdaptiveCriticWAC(ACDConfig(seed=3, mode="dhp", wind=False))
    path = ctrl.save(tmp_path / "w.npz")
    back = AdaptiveCriticWAC.load(path)
    assert back.config.mode == "dhp" and back.config.wind is False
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


def test_generator_only_variant_never_moves_the_wind_channels():
    ctrl = AdaptiveCriticWAC(ACDConfig(wind=False, seed=4))
    ctrl.action.W2 *= 100
    rng = np.random.default_rng(0)
    for k in range(20):
        u = ctrl.act(WideAreaState(k / 60, k / 60, rng.normal(size=4) * 1e-3, rng.normal(size=2) * 1e-2, {}))
        assert np.all(u[4:] == 0.0) and np.any(u[:4] != 0.0)
        assert np.all(np.abs(u) <= 0.1 + 1e-12)


def test_disturbances_exclude_the_test_scenarios():
    for d in sample_disturbances(300, seed=5):
        assert not (d.kind == "fault" and d.target == "13")
        assert not (d.kind == "pulse" and d.target == "G2")


@pytest.fixture(scope="module")
def trained():
    return train(ACDConfig(seed=0), n_identify=10, n_adapt=12, n_eval=4, seed=0, cache=SystemCache())


def test_identifier_predicts_better_than_persistence(trained):
    # stated bound: held-out one-step RMSE at most 0.9 x that of predicting x(t+1) = x(t)
    _, rep = trained
    assert rep.identifier_rmse_heldout < 0.9 * rep.persistence_rmse_heldout


def test_pretraining_lowers_the_held_out_episode_cost(trained):
    _, rep = trained
    assert rep.cost_trained < rep.cost_untrained
    assert not rep.skipped or len(rep.skipped) < 3


def test_training_is_reproducible_from_the_seed(trained):
    ctrl, rep = trained
    again, rep2 = train(ACDConfig(seed=0), n_identify=10, n_adapt=12, n_eval=4, seed=0, cache=SystemCache())
    assert rep2.cost_trained == rep.cost_trained
    for k, v in ctrl.state_dict().items():
        assert np.array_equal(v, again.state_dict()[k])
