"""The fair baselines (issue 7, item 3): multi-channel residue damper, LQG, Stable-Baselines3 policy.

All drive the adaptive critic's six actuators. Design claims are checked on the full linear model by an
independent route (a discrete-time run of the runtime controller, ringdown against the design), the
nonlinear claim on the paper's case 2 against PSS alone.
"""

import copy
import json
import math

import numpy as np
import pytest

from wadc.analysis.ringdown import dominant_mode
from wadc.case.loader import load_case
from wadc.control.lqr import LQGController, _zoh, closed_loop_check, closed_loop_matrix, design_lqg, modal_truncation
from wadc.control.pod import (WAC_CHANNELS, MultiChannelWAC, _closed_loop, design_multichannel_pod,
                              linearize_wide_area)
from wadc.errors import WeightsError
from wadc.measurements.pmu import PMUConfig, WideAreaState
from wadc.sim.system import build_system
from wadc.studies.paper import Study


@pytest.fixture(scope="module")
def wa():
    return linearize_wide_area(build_system(load_case("kundur-wind")))


@pytest.fixture(scope="module")
def study(wa):
    st = Study()
    st.baselines._model = wa           # one linearisation for the module
    return st


def _states(wa, y_speeds, y_farm, t, stamp):
    """The WideAreaState the PMU layer would build from linear speed deviations."""
    M = wa.inertia
    coi = M @ y_speeds / M.sum()
    raw = {f"{m}.omega": 1.0 + v for m, v in zip(wa.machines, y_speeds)}
    raw["WF.f"] = 1.0 + y_farm
    return WideAreaState(t, stamp, y_speeds - coi, np.array([y_farm - coi, 0.0]), raw)


def _linear_run(wa, ctrl, delay, T=1 / 60, n=900, pulse=12, size=0.1):
    """Full linear plant (ZOH at T) with a runtime controller; returns t, omega_1 - omega_3, and the run."""
    lm = wa.lm
    A, B = lm.A, lm.B[:, [wa.input_index(c) for c in ctrl.channels]]
    Ad, Bd = _zoh(A, B, T)
    names = lm.outputs
    Cs = lm.C[[names.index(f"{m}.omega") for m in wa.machines]]
    Cf = lm.C[names.index("WF.f")]
    x = np.zeros(A.shape[0])
    kick = np.zeros(B.shape[1])
    kick[0] = size
    for _ in range(pulse):               # a 0.2 s pulse on G1's exciter: every mode rings
        x = Ad @ x + Bd @ kick
    xs, w31 = [], []
    ctrl.reset()
    for k in range(n):
        xs.append(x)
        y = Cs @ x
        w31.append(y[0] - y[2])
        m = k - delay
        u = np.zeros(B.shape[1])
        if m >= 0:
            ym = Cs @ xs[m]
            u = np.clip(ctrl.act(_states(wa, ym, Cf @ xs[m], k * T, m * T)), -0.1, 0.1)
        x = Ad @ x + Bd @ u
    return np.arange(n) * T, np.array(w31), xs


# -- multi-channel conventional damper ------------------------------------------------------------------

def test_multichannel_design_reaches_target_and_the_runtime_damper_delivers_it(wa):
    d = design_multichannel_pod(model=wa, target_damping=0.25)
    assert [c.actuator for c in d.channels] != [] and {c.actuator for c in d.channels} == set(WAC_CHANNELS)
    zeta = -d.mode_closed.real / abs(d.mode_closed)
    assert abs(zeta - 0.25) < 0.002                       # the bisection's tolerance
    assert d.min_damping_other > 0.05                     # no other mode pushed towards instability
    # every channel shares the work and was designed with the earlier ones closed
    assert all(c.damping_closed >= c.damping_open - 1e-6 for c in d.channels)
    # with all gains zero the assembled loop is the open loop (known answer)
    B = wa.lm.B
    rows = [wa.signal_row(c.input_signal) for c in d.channels]
    ev0 = np.linalg.eigvals(_closed_loop(wa.lm.A, B[:, [wa.input_index(c.actuator) for c in d.channels]], rows,
                                         [(k, c, 0.0) for k, c in enumerate(d.channels)]))
    assert np.min(np.abs(ev0 - d.mode_open)) < 1e-8
    # independent route: the discretised runtime damper on the linear plant, no latency, ringdown of omega_31
    t, w31, _ = _linear_run(wa, MultiChannelWAC(d, 1 / 60), delay=0)
    mode = dominant_mode(t[60::3], w31[60::3], fmin=0.4, fmax=0.9)      # 20 samples/s: ample at 0.64 Hz
    assert abs(mode.damping_ratio - 0.25) < 0.02, mode
    t, w31o, _ = _linear_run(wa, _Silent(), delay=0)
    assert dominant_mode(t[60::3], w31o[60::3], fmin=0.4, fmax=0.9).damping_ratio < 0.15


class _Silent:
    channels = list(WAC_CHANNELS)

    def reset(self):
        pass

    def act(self, state):
        return np.zeros(6)


def test_multichannel_damper_beats_pss_alone_on_case2(study):
    pss = study.run("case2-fault", "pss").metrics
    mc = study.run("case2-fault", "conv-wac-mc")
    assert mc.log.channels == WAC_CHANNELS and not mc.log.fallbacks
    assert mc.metrics["iae_omega31"] < 0.8 * pss["iae_omega31"]
    assert mc.metrics["damping_ratio"] > pss["damping_ratio"] + 0.05


# -- LQG ------------------------------------------------------------------------------------------------

def test_lqg_closed_loop_on_the_full_model_with_latency(wa):
    d = design_lqg(pmu=PMUConfig(rate=60.0, latency=0.05), model=wa)
    assert d.delay == 3 and d.Ad.shape == (6, 6)          # 50 ms at 60 frames/s; three modes kept
    assert d.worst_radius < 1.0
    assert d.checked_damping >= 0.25                      # at least the conventional dampers' target
    # known answer: without feedback the check returns the plant's inter-area mode
    K = d.K.copy()
    d.K[...] = 0.0
    mode, _ = closed_loop_check(d, wa, d.delay)
    d.K[...] = K
    lam0 = min((s for s in np.linalg.eigvals(wa.lm.A) if 2 * math.pi * 0.2 < s.imag < 2 * math.pi * 1.0),
               key=lambda s: s.imag)
    assert abs(mode - lam0) < 1e-6
    # the matrix whose eigenvalues are checked is the runtime controller's loop: same trajectory
    n = wa.lm.A.shape[0]
    t, w31, xs = _linear_run(wa, LQGController(d), delay=d.delay, n=240, size=1e-4)
    Mcl = closed_loop_matrix(d, wa, d.delay)
    s = np.zeros(Mcl.shape[0])
    s[:n] = xs[0]
    traj = []
    for _ in range(240):
        traj.append(s[:n])
        s = Mcl @ s
    assert np.allclose(np.array(traj), np.array(xs), rtol=0, atol=1e-9 * np.abs(xs).max())
    # the latency matters: the same controller checked with a 12-frame delay damps less
    worse, _ = closed_loop_check(d, wa, 12)
    assert -worse.real / abs(worse) < d.checked_damping - 0.1


def test_lqg_observer_converges_on_a_linear_run(wa):
    """The Kalman filter, fed delayed PMU speeds of the full linear plant ringing after a pulse, tracks the
    plant's modal state (exact for the kept modes: z = W x evolves as the reduced model). Observed with the
    feedback off, so that the state keeps ringing while the error must shrink relative to it."""
    d = design_lqg(pmu=PMUConfig(rate=60.0, latency=0.05), model=wa)
    d.K[...] = 0.0
    B = wa.lm.B[:, [wa.input_index(c) for c in d.channels]]
    Cy = np.array([wa.signal_row(s) for s in d.outputs])
    W = modal_truncation(wa.lm.A, B, Cy, wa.lm.states)[4]

    class Probe(LQGController):
        def act(self, state):
            u = super().act(state)
            self.trace.append((self.idx, self.zf.copy()))    # filtered estimate at frame idx
            return u
    ctrl = Probe(d)
    ctrl.trace = []
    _, _, xs = _linear_run(wa, ctrl, delay=d.delay, n=400)
    rel = np.array([np.linalg.norm(z - W @ xs[i]) / np.linalg.norm(W @ xs[i]) for i, z in ctrl.trace])
    assert rel[0] > 0.4                        # the filter starts from zero while the plant rings
    assert rel[180] < 0.15 and rel[390] < 0.03, rel[[0, 60, 180, 390]]


def test_a_critic_on_the_lqg_prior_starts_as_the_lqg_and_the_prior_predicts_with_the_sum(wa, tmp_path):
    """A residual critic (``AdaptiveCriticWAC.prior``): with the action network's output layer at zero it is
    the LQG itself, bit for bit, run after run (the prior is reset with the critic); with a correction, the
    plant gets the clipped sum and the LQG's prediction over the latency is fed that sum at the frame it was
    asked for, not its own output. It cannot be certified or saved."""
    from wadc.control.acd import AdaptiveCriticWAC
    from wadc.control.certify import realise
    d = design_lqg(pmu=PMUConfig(rate=60.0, latency=0.05), model=wa)
    _, w_lqg, _ = _linear_run(wa, LQGController(d), delay=d.delay, n=240, size=1e-3)
    critic = AdaptiveCriticWAC()
    critic.learning = False
    critic.prior = LQGController(d)
    corrected = copy.deepcopy(critic)
    critic.action.W2[...] = 0.0
    critic.action.b2[...] = 0.0
    for _ in range(2):                   # the second run starts from a reset LQG, not the first run's end
        _, w_zero, _ = _linear_run(wa, critic, delay=d.delay, n=240, size=1e-3)
        np.testing.assert_array_equal(w_zero, w_lqg)

    sent, asked = [], []

    class Recording(LQGController):
        def act(self, state):
            asked.append(int(round(state.t / self.design.T)))
            return super().act(state)

        def applied(self, u):
            super().applied(u)
            sent.append((self.k, self.u_hist[asked[-1]].copy()))
    corrected.action.W2 *= 300.0            # a correction large enough to move the plant
    corrected.prior = Recording(d)
    totals = []
    act = corrected.act
    corrected.act = lambda state: totals.append(act(state)) or totals[-1]
    _, w_res, _ = _linear_run(wa, corrected, delay=d.delay, n=240, size=1e-3)
    assert np.max(np.abs(w_res - w_lqg)) > 1e-3 * np.max(np.abs(w_lqg))
    assert len(sent) == len(totals) == len(asked)
    assert all(k == j and np.array_equal(u, v) for (k, u), v, j in zip(sent, totals, asked))
    assert max(np.max(np.abs(v)) for v in totals) <= 0.1
    with pytest.raises(TypeError, match="with a prior"):
        realise(corrected, wa, 1 / 60, 3)
    with pytest.raises(ValueError, match="correction on a prior"):
        corrected.save(tmp_path / "residual.npz")
    with pytest.raises(RuntimeError, match="before its first act"):
        LQGController(d).applied(np.zeros(6))


def test_a_critic_observing_its_prior_sees_the_prior_output_and_is_charged_on_the_sum(wa):
    """``observe_prior``: the prior's output at each decision (scaled by u_max) follows the spec's entries of
    x, so the identifier predicts it; the stage cost charges R on correction + prior output (the sum the plant
    is asked for), its gradients match finite differences, and the spec-sized true state of the yardstick
    keeps the plain cost; pre-training's critic targets, TD(lambda) returns and the action network's rollout
    objective charge the same sum. With the output layer at zero it is still the LQG bit for bit. Online
    learning, which this cost is not compiled for, is refused."""
    from wadc.control.acd import ACDConfig, AdaptiveCriticWAC
    from wadc.control.training import lambda_returns
    d = design_lqg(pmu=PMUConfig(rate=60.0, latency=0.05), model=wa)
    _, w_lqg, _ = _linear_run(wa, LQGController(d), delay=d.delay, n=240, size=1e-3)
    with pytest.raises(ValueError, match="give the prior"):
        AdaptiveCriticWAC(observe_prior=True)
    with pytest.raises(ValueError, match="learn_online=False"):
        AdaptiveCriticWAC(prior=LQGController(d), observe_prior=True)
    critic = AdaptiveCriticWAC(ACDConfig(learn_online=False), prior=LQGController(d), observe_prior=True)
    nx0, nu = critic.spec.n_x, critic.n_u
    assert critic.n_x == nx0 + nu and critic.n_s == 2 * (nx0 + nu) + critic.config.u_taps * nu + 1
    trained_policy = copy.deepcopy(critic.action)
    critic.action.W2[...] = 0.0
    critic.action.b2[...] = 0.0
    critic.learning = True
    with pytest.raises(ValueError, match="online learning of a critic that observes its prior"):
        _linear_run(wa, critic, delay=d.delay, n=20, size=1e-3)
    critic.learning = False
    outputs, seen = [], []
    act, correction = critic.prior.act, critic.correction
    critic.prior.act = lambda state: outputs.append(np.asarray(act(state), dtype=float)) or outputs[-1]

    def recording(state, prior_u=None):
        u = correction(state, prior_u)
        seen.append(critic.s[nx0:nx0 + nu].copy())      # the information state of the last decision
        return u
    critic.correction = recording
    _, w_zero, _ = _linear_run(wa, critic, delay=d.delay, n=240, size=1e-3)
    np.testing.assert_array_equal(w_zero, w_lqg)
    every = critic.config.decide_every
    decided = np.array([o for k, o in enumerate(outputs) if k % every == 0]) / critic.config.u_max
    held = np.array(seen[::every])
    np.testing.assert_allclose(held, decided, rtol=1e-12, atol=0.0)
    assert np.max(np.abs(decided)) > 0.01         # the LQG acts on the pulse (1.5 % of u_max), and x carries it

    rng = np.random.default_rng(3)
    x, u = rng.normal(0, 0.5, critic.n_x), rng.normal(0, 0.3, nu)
    plain = AdaptiveCriticWAC()
    total = u + x[nx0:]
    for learn in (False, True):
        assert math.isclose(critic.utility(x, u, learn=learn), plain.utility(x[:nx0], total, learn=learn),
                            rel_tol=1e-12)
    assert math.isclose(critic.utility(x[:nx0], total), plain.utility(x[:nx0], total), rel_tol=1e-12)
    dx, du = critic.utility_grads(x, u)
    eps = 1e-6
    for j in range(critic.n_x):
        e = np.zeros(critic.n_x)
        e[j] = eps
        fd = (critic.utility(x + e, u, learn=True) - critic.utility(x - e, u, learn=True)) / (2 * eps)
        assert math.isclose(dx[j], fd, rel_tol=1e-6, abs_tol=1e-9), j
    for j in range(nu):
        e = np.zeros(nu)
        e[j] = eps
        fd = (critic.utility(x, u + e, learn=True) - critic.utility(x, u - e, learn=True)) / (2 * eps)
        assert math.isclose(du[j], fd, rel_tol=1e-6, abs_tol=1e-9), j
    with pytest.raises(ValueError, match="entries, got"):
        critic.utility(x[:nx0 - 1], u)

    # what pre-training learns from: with the critic's output at zero, J = 0 and each of them is the stage cost
    critic.action.copy_from(trained_policy)
    critic.critic.W2[...] = 0.0
    critic.critic.b2[...] = 0.0
    S = rng.normal(0, 0.3, (5, critic.n_s))
    S[:, -1] = 0.2                                     # a frame age within the critic's reach
    U, S1 = rng.normal(0, 0.3, (5, nu)), rng.normal(0, 0.3, (5, critic.n_s))
    on_sum = critic.utility(S[:, :critic.n_x], U, learn=True)
    assert np.min(np.abs(on_sum - plain.utility(S[:, :nx0], U, learn=True))) > 1e-4   # the sum matters here
    np.testing.assert_allclose(critic.critic_targets(S, U, S1)[:, 0], on_sum, rtol=1e-12)
    np.testing.assert_allclose(lambda_returns(critic, S, U, S1, 0.0, 0.0), on_sum, rtol=1e-12)
    policy = critic.policy(S)[0]
    assert np.max(np.abs(policy)) > 1e-3
    _, total = critic.rollout_gradient(S, 1)
    assert math.isclose(total, float(np.mean(critic.utility(S[:, :critic.n_x], policy, learn=True))), rel_tol=1e-9)


def test_training_a_residual_critic_starts_at_the_prior_on_the_yardstick():
    """``train(prior=..., init="zero")``: the initial policy's held-out cost is the prior's own; the inits that
    imitate a whole policy, a prior on other channels and "zero" without a prior are refused; so is a critic
    that observes its prior with online learning on."""
    from wadc.control.acd import ACDConfig
    from wadc.control.training import SystemCache, heldout_cost, train
    cache = SystemCache()
    d = design_lqg(cache.get(12.0, 1.0), PMUConfig(rate=60.0, latency=0.05))
    ctrl, rep = train(prior=LQGController(d), init="zero", n_identify=1, n_iter=0, n_eval=1, n_val=1, cache=cache)
    assert rep.init == "zero" and rep.kept_iteration == 0
    assert not ctrl.action.W2.any() and not ctrl.action.b2.any()
    lqg_alone = heldout_cost(LQGController(d), rep.initial, n_eval=1, cache=cache)
    assert math.isclose(rep.heldout_cost_init, lqg_alone, rel_tol=1e-12), (rep.heldout_cost_init, lqg_alone)

    class Wrong:
        channels = ["G1.exc.vaux"]
    with pytest.raises(ValueError, match="same channels"):
        train(prior=Wrong(), init="zero", n_identify=1, n_iter=1, cache=cache)
    with pytest.raises(ValueError, match="not a correction"):
        train(prior=LQGController(d), init="teacher", cache=cache)
    with pytest.raises(ValueError, match="needs one"):
        train(init="zero", cache=cache)
    with pytest.raises(ValueError, match="learn_online=False"):
        train(prior=LQGController(d), init="zero", observe_prior=True, n_identify=1, n_iter=0, cache=cache)
    observing, rep = train(ACDConfig(learn_online=False), prior=LQGController(d), init="zero", observe_prior=True,
                           n_identify=1, n_iter=0, n_eval=1, n_val=1, cache=cache)
    assert observing.n_prior == observing.n_u and rep.kept_iteration == 0
    assert math.isclose(rep.heldout_cost_init, lqg_alone, rel_tol=1e-12), (rep.heldout_cost_init, lqg_alone)


def test_lqg_beats_pss_alone_on_case2(study):
    pss = study.run("case2-fault", "pss").metrics
    lq = study.run("case2-fault", "lqr")
    assert lq.log.channels == WAC_CHANNELS and not lq.log.fallbacks
    assert lq.metrics["iae_omega31"] < 0.8 * pss["iae_omega31"]
    assert lq.metrics["settling_time_s"] < min(pss["settling_time_s"], 6.0)
    # the LQG leaves no inter-area swing to measure after clearing (fewer than 3 extrema): that, or a
    # damping clearly above PSS alone
    zeta = lq.metrics["damping_ratio"]
    if math.isnan(zeta):
        assert any("no oscillatory mode" in n for n in lq.metrics["damping_notes"])
    else:
        assert zeta > pss["damping_ratio"] + 0.05


# -- SB3 ------------------------------------------------------------------------------------------------

def test_sb3_default_budget_is_the_adaptive_critics():
    """The SB3 agent gets the simulated seconds of the adaptive critic's full pre-training (counted against
    the episodes train() actually runs in tests/test_acd.py)."""
    from wadc.control.sb3_baseline import default_simulated_seconds
    from wadc.control.training import BUDGETS, pretraining_simulated_seconds
    assert default_simulated_seconds() == pretraining_simulated_seconds(**BUDGETS["full"]) == 1248.0


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    pytest.importorskip("stable_baselines3")
    from wadc.control.sb3_baseline import train_sb3
    path = tmp_path_factory.mktemp("sb3") / "policy.npz"
    return path, train_sb3(path, seed=1, simulated_seconds=4.0)


def test_tiny_sb3_training_loads_back_with_identical_actions(tiny_policy):
    from wadc.control.sb3_baseline import SB3Controller
    path, ctrl = tiny_policy
    loaded = SB3Controller.load(path)
    assert loaded.config["simulated_seconds"] == pytest.approx(4.0, abs=1 / 60)
    assert loaded.config["frame_age"] is True            # the observation has the frame age, as the critic's
    obs = np.random.default_rng(0).uniform(-3, 3, (50, 13))
    a = np.array([ctrl.policy(o) for o in obs])
    assert np.array_equal(a, np.array([loaded.policy(o) for o in obs]))
    sb3 = ctrl.model.predict(obs.astype(np.float32), deterministic=True)[0]
    assert np.allclose(a, np.clip(sb3, -1, 1), atol=1e-5)          # float32 torch against float64 numpy
    assert not np.allclose(a, a[0])                                 # the policy depends on its input


@pytest.mark.parametrize("algo", ["PPO", "SAC"])
def test_exported_policy_acts_as_sb3_predicts(algo, tmp_path):
    """Export of both actor layouts (PPO's Gaussian mean, SAC's squashed mean), without training."""
    sb3 = pytest.importorskip("stable_baselines3")
    from wadc.control.gym_env import WideAreaDampingEnv
    from wadc.control.sb3_baseline import SB3Controller, export_policy
    env = WideAreaDampingEnv(t_end=0.5, seed=0)
    model = getattr(sb3, algo)("MlpPolicy", env, seed=2, device="cpu", policy_kwargs={"net_arch": [16, 16]})
    ctrl = export_policy(model, env)
    ctrl.save(tmp_path / "p.npz")
    loaded = SB3Controller.load(tmp_path / "p.npz")
    obs = np.random.default_rng(1).uniform(-5, 5, (40, 13))
    ours = np.array([loaded.policy(o) for o in obs])
    theirs = model.predict(obs.astype(np.float32), deterministic=True)[0]
    assert loaded.config["squash"] == ("tanh" if algo == "SAC" else "none")
    assert np.allclose(ours, np.clip(theirs, -1, 1), atol=1e-5)
    assert np.ptp(ours) > 1e-3           # PPO initialises its action head with gain 0.01


def test_malformed_policy_files_are_clear_errors(tiny_policy, tmp_path):
    from wadc.control.sb3_baseline import SB3Controller
    path, _ = tiny_policy
    with np.load(path, allow_pickle=False) as z:
        good = {k: z[k] for k in z.files}

    def write(name, arrays):
        p = tmp_path / name
        np.savez(p, **arrays)
        return p
    cfg = json.loads(str(good["config_json"]))
    cases = {
        "not-npz.npz": ("not a readable", None),
        "no-config.npz": ("missing 'config_json'", {k: v for k, v in good.items() if k != "config_json"}),
        "format.npz": ("expected 'wadc-sb3-policy'", {**good, "config_json": np.array(json.dumps({**cfg, "format": "x"}))}),
        "shape.npz": ("'layer1.W' has shape", {**good, "layer1.W": good["layer1.W"][:, :3]}),
        "nan.npz": ("not finite", {**good, "head.b": np.full(6, np.nan)}),
        "missing.npz": ("missing array 'head.W'", {k: v for k, v in good.items() if k != "head.W"}),
        "channels.npz": ("not the wide-area actuators",
                         {**good, "config_json": np.array(json.dumps({**cfg, "channels": cfg["channels"][:5]}))}),
        "pickle.npz": ("not a readable plain array", {**good, "head.b": np.array([{"x": 1}], dtype=object)}),
    }
    for name, (msg, arrays) in cases.items():
        p = tmp_path / name
        if arrays is None:
            p.write_bytes(b"PK\x03\x04 this is no zip")
        else:
            p = write(name, arrays)
        with pytest.raises(WeightsError, match=msg) as err:
            SB3Controller.load(p)
        assert str(p) in str(err.value)
    with pytest.raises(WeightsError, match="no such policy file"):
        SB3Controller.load(tmp_path / "absent.npz")


def _frame(t: float, w1: float):
    from wadc.measurements.pmu import WideAreaState
    return WideAreaState(t=t + 0.05, timestamp=t, x_G=np.zeros(4), x_w=np.zeros(2),
                         raw={"G1.omega": 1.0 + w1, "G3.omega": 1.0})


def _pod(K: float = 30.0):
    from wadc.control.pod import PODDesign
    return PODDesign("G1.omega - G3.omega", "WF.dp_wac", complex(-0.1, 4.0), complex(1.0, 0.0), 40.0, 2,
                     0.4, 0.3, 0.12, 10.0, K, 0.02, 0.25, 0.25, complex(-1.0, 4.0))


def test_conventional_damper_saturates_at_the_actuator_limit():
    """A large swing drives the lead-lag to its +-0.1 pu limit (not past the supervisor's 10x refusal)."""
    from wadc.control.pod import ConventionalWAC
    ctrl = ConventionalWAC(_pod(), 1 / 60)
    u = [float(ctrl.act(_frame(k / 60, 0.02 * np.sin(4.0 * k / 60)))[0]) for k in range(120)]
    assert max(np.abs(u)) == pytest.approx(0.1) and min(u) == pytest.approx(-0.1)


def test_conventional_damper_keeps_the_clock_through_lost_frames():
    """A lost frame advances the filter one period on the held input: the output after a gap equals a
    run that received the held value at that instant, and differs from a run on a compressed clock."""
    from wadc.control.pod import ConventionalWAC
    p = 1 / 60
    y = [1e-4 * np.sin(4.0 * k * p) for k in range(12)]
    lossy, held, compressed = (ConventionalWAC(_pod(1.0), p) for _ in range(3))
    frames_lossy = [(k, y[k]) for k in range(12) if k not in (5, 6)]
    out_lossy = [float(lossy.act(_frame(k * p, v))[0]) for k, v in frames_lossy]
    out_held = [float(held.act(_frame(k * p, y[4] if k in (5, 6) else y[k]))[0]) for k in range(12)]
    out_comp = [float(compressed.act(_frame(i * p, v))[0]) for i, (_, v) in enumerate(frames_lossy)]
    assert out_lossy[-1] == pytest.approx(out_held[-1], rel=1e-12, abs=1e-15)
    assert abs(out_lossy[-1] - out_comp[-1]) > 1e-3 * abs(out_lossy[-1])


def test_policies_saved_without_the_frame_age_still_load_and_act(tmp_path):
    """A policy from before the frame age was observed (12 inputs, no 'frame_age') runs as it was trained;
    a 'frame_age' that is not a boolean is refused."""
    from wadc.control.acd import AdaptiveCriticWAC
    from wadc.control.sb3_baseline import FORMAT, VERSION, SB3Controller
    rng = np.random.default_rng(2)
    cfg = {"format": FORMAT, "version": VERSION, "hidden": [8], "activation": "tanh", "u_max": 0.1,
           "channels": AdaptiveCriticWAC().channels, "speed_scale": 0.004, "edot_scale": 0.5}
    old = SB3Controller([(rng.normal(0, 0.5, (8, 12)), np.zeros(8))], (rng.normal(0, 0.5, (6, 8)), np.zeros(6)), cfg)
    old.save(tmp_path / "old.npz")
    loaded = SB3Controller.load(tmp_path / "old.npz")
    st = WideAreaState(1.0, 0.7, np.full(4, 1e-3), np.array([1e-3, 0.0]), {})
    assert np.array_equal(loaded.act(st), old.fresh().act(st))
    bad = SB3Controller(old.layers, old.head, {**cfg, "frame_age": "yes"})
    bad.save(tmp_path / "bad.npz")
    with pytest.raises(WeightsError, match="frame_age"):
        SB3Controller.load(tmp_path / "bad.npz")


def test_a_policy_file_carries_a_checksum_and_an_edited_one_is_refused(tmp_path):
    """Like the critics' weights, a saved SB3 policy is verified on load: an array edited after saving (every
    value of layer0.W set to 1, which used to run) is refused; a version-1 file (before checksums) still loads;
    a version-2 file without its checksum does not."""
    import json as _json
    from wadc.control.acd import AdaptiveCriticWAC
    from wadc.control.sb3_baseline import FORMAT, SB3Controller
    rng = np.random.default_rng(3)
    cfg = {"format": FORMAT, "version": 1, "hidden": [8], "activation": "tanh", "u_max": 0.1,
           "channels": AdaptiveCriticWAC().channels, "speed_scale": 0.004, "edot_scale": 0.5, "frame_age": True}
    pol = SB3Controller([(rng.normal(0, 0.5, (8, 13)), np.zeros(8))], (rng.normal(0, 0.5, (6, 8)), np.zeros(6)), cfg)
    pol.save(tmp_path / "p.npz")
    loaded = SB3Controller.load(tmp_path / "p.npz")
    assert loaded.config["version"] == 2 and "checksum" not in loaded.config
    with np.load(tmp_path / "p.npz", allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    edited = dict(arrays, **{"layer0.W": np.ones_like(arrays["layer0.W"])})
    np.savez(tmp_path / "edited.npz", **edited)
    with pytest.raises(WeightsError, match="checksum mismatch"):
        SB3Controller.load(tmp_path / "edited.npz")
    stored = _json.loads(str(arrays["config_json"]))
    v1 = {k: v for k, v in stored.items() if k != "checksum"} | {"version": 1}
    np.savez(tmp_path / "v1.npz", **dict(arrays, config_json=np.array(_json.dumps(v1))))
    assert np.array_equal(SB3Controller.load(tmp_path / "v1.npz").layers[0][0], arrays["layer0.W"])
    v2 = {k: v for k, v in stored.items() if k != "checksum"}
    np.savez(tmp_path / "v2.npz", **dict(arrays, config_json=np.array(_json.dumps(v2))))
    with pytest.raises(WeightsError, match="'checksum' missing"):
        SB3Controller.load(tmp_path / "v2.npz")
