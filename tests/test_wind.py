"""The DFIG wind farm and the paper's modified two-area system (issue 3).

Expected values come from the model's own design (docstring of wadc.models.wind) or from physics: the
P and Q loops against their designed cascade; the two-mass drive train's torsional frequency from Ht, Hg,
Ks, Ds; energy conserved up to integration error.
"""

import copy
import math

import numpy as np
import pytest

from wadc.analysis.linear import electromechanical_modes, linearize
from wadc.case.loader import case_from_dict, load_case
from wadc.errors import CaseError, InitializationError
from wadc.sim.events import InputStep
from wadc.sim.scenario import add_scenario
from wadc.sim.simulator import Simulator
from wadc.sim.system import build_system


@pytest.fixture(scope="module")
def raw():
    return load_case("kundur-wind").model_dump(by_alias=True, exclude={"source", "variant"})


@pytest.fixture(scope="module")
def wind():
    return build_system(load_case("kundur-wind"))


def _system(raw, **dfig):
    data = copy.deepcopy(raw)
    data["wind_farm"][0]["model"] = {"model": "DFIG", **dfig}
    return build_system(case_from_dict(data))


def test_initialisation_and_dispatch(wind):
    r = wind.rhs(wind.z0())
    assert np.abs(r[:wind.nx]).max() < 1e-6 and np.abs(r[wind.nx:]).max() < 1e-8
    pf = wind.pf
    p = dict(zip([g.id for g in wind.case.generator], pf.gen_p * 100))
    assert p["G1"] == pytest.approx(690) and p["G2"] == pytest.approx(690) and p["G4"] == pytest.approx(690)
    # swing machine, balancing the losses: the paper quotes 710 MW, this network gives 675 (about 80 MW of
    # losses where the paper's figures imply 115; docs/wind.md); the bound is the paper's -10 % / +1 %
    assert 640 < p["G3"] < 720
    sf, _ = wind.branches.flows(pf.V)
    tie = sum(sf[wind.branches.index(n)].real for n in ("L7-8a", "L7-8b")) * 100
    assert 360 < tie < 420              # "about 400 MW on the tie line" (paper) +-5 %; measured 381
    w = dict(zip(wind.signal_names, wind.w0))
    assert 200 < w["WF.P"] * 210 < 211     # near rated (210 MW)
    assert 1.1 < w["WF.omega_r"] < 1.2     # the paper's Fig. 7


def test_steady_state_on_mppt_curve(wind):
    inst = wind.by_name["WF"]
    v = inst.values
    w = dict(zip(wind.signal_names, wind.w0))
    k_opt = v["p_max"] / v["omega_rated"] ** 3
    assert w["WF.P"] == pytest.approx(k_opt * w["WF.omega_r"] ** 3, rel=1e-9)
    assert w["WF.pss"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("channel,quantity,tau", [("WF.dp_wac", "WF.P", "tau_p"), ("WF.dq_wac", "WF.Q", "tau_q")])
def test_reference_steps_follow_the_loop_design(raw, channel, quantity, tau):
    """Step of 0.05 pu on the wide-area input, local loops frozen, against the designed cascade
    (outer integral loop tau around the inner current loop tau_i): 1 / (tau tau_i s^2 + tau s + 1)."""
    from scipy.signal import step
    s = _system(raw, mppt=0.0, Kv=0.0)
    sim = Simulator(s, step=0.001, tol=1e-9)
    y0 = sim.get(quantity)
    sim.add(InputStep(channel, 0.05, 0.5))
    res = sim.run(1.5)
    y = (res[quantity] - y0) / 0.05
    v = s.by_name["WF"].values
    t_model = np.linspace(0, 1, 20001)
    _, y_model = step(([1.0], [v[tau] * v["tau_i"], v[tau], 1.0]), T=t_model)
    t63_model = t_model[np.argmax(y_model > 0.632)]
    ts_model = t_model[np.flatnonzero(np.abs(y_model - 1) > 0.05)[-1]]
    after = res.t >= 0.5
    t, yy = res.t[after] - 0.5, y[after]
    t63 = t[np.argmax(yy > 0.632)]
    ts = t[np.flatnonzero(np.abs(yy - 1) > 0.05)[-1]]
    assert abs(yy[-1] - 1) < 0.05
    # measured (session 13): 63 % time +19 % (P) / +11 % (Q), 5 % settling -23 % / -26 % against the two-pole
    # design, which leaves out the rest of the converter's and the network's dynamics; the bounds sit above that
    assert abs(t63 - t63_model) < 0.25 * t63_model
    assert abs(ts - ts_model) < 0.35 * ts_model


def test_rotor_accelerates_and_pitch_engages_when_power_is_cut(raw):
    s = _system(raw, mppt=0.0)
    sim = Simulator(s)
    sim.add(InputStep("WF.dp_wac", -0.5, 0.5))
    res = sim.run(6.0)
    om, beta = res["WF.omega_r"], res["WF.beta"]
    assert om[np.searchsorted(res.t, 0.8)] > om[0] + 0.005
    omega_max = s.by_name["WF"].values["omega_max"]
    first_over = np.flatnonzero(om > omega_max)[0]
    assert np.all(beta[:first_over] < 1e-9)            # no pitch below the threshold
    assert beta.max() > 1.0                             # pitch acts above it
    assert om[-1] < om.max()                            # and pulls the speed back


def test_torsional_mode_matches_two_mass_formula(raw):
    # MPPT frozen: the analytic two-mass model assumes a generator torque that does not follow speed
    s = _system(raw, mppt=0.0)
    v = s.by_name["WF"].values
    wb = 2 * math.pi * 60
    a = v["Ds"] * (v["Ht"] + v["Hg"]) / (2 * v["Ht"] * v["Hg"])
    w0 = math.sqrt(v["Ks"] * wb * (v["Ht"] + v["Hg"]) / (2 * v["Ht"] * v["Hg"]))
    f_analytic = math.sqrt(w0 ** 2 - (a / 2) ** 2) / (2 * math.pi)
    modes = [m for m in linearize(s).modes() if m.dominant(1)[0][0] in ("WF.theta_tw", "WF.omega_r")]
    assert len(modes) == 1
    assert abs(modes[0].frequency_hz - f_analytic) / f_analytic < 0.02


def test_energy_balance_of_the_drive_train(raw):
    s = _system(raw)
    sim = Simulator(s, step=0.002, tol=1e-9)
    sim.add(InputStep("WF.dp_wac", -0.3, 0.5), InputStep("WF.dp_wac", 0.0, 1.5))
    res = sim.run(4.0)
    v = s.by_name["WF"].values
    wt, wr, th = res["WF.omega_t"], res["WF.omega_r"], res["WF.theta_tw"]
    energy = v["Ht"] * wt ** 2 + v["Hg"] * wr ** 2 + v["Ks"] * th ** 2 / (2 * 2 * math.pi * 60)
    power = res["WF.Pm"] - res["WF.Te"] * wr - v["Ds"] * (wt - wr) ** 2
    t = res.t
    keep = np.concatenate([[True], np.diff(t) > 0])
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (power[keep][1:] + power[keep][:-1]) * np.diff(t[keep]))])
    change = energy[keep] - energy[0]
    assert np.abs(change).max() > 0.01
    assert np.abs(change - integral).max() < 1e-3 * np.abs(change).max()


@pytest.mark.parametrize("scenario", ["case1-vref", "case2-fault"])
@pytest.mark.parametrize("variant", [None, "no-pss"])
def test_paper_scenarios_run_to_completion(scenario, variant):
    case = load_case("kundur-wind", variant=variant)
    sim = Simulator(build_system(case))
    add_scenario(sim, case, scenario)
    res = sim.run(15.0)
    assert res.t[-1] == 15.0
    om = res["WF.omega_r"]
    assert np.all(np.isfinite(res.Z)) and np.all(np.isfinite(res.W)) and om.max() < 1.4


def test_frozen_farm_behaves_as_negative_load(raw):
    frozen = _system(raw, mppt=0.0, Kv=0.0)
    w = dict(zip(frozen.signal_names, frozen.w0))
    data = copy.deepcopy(raw)
    farm = data.pop("wind_farm")[0]
    data["wind_farm"] = []
    data["load"].append({"id": "negative", "bus": farm["bus"], "p_mw": -w["WF.P"] * 210, "q_mvar": -w["WF.Q"] * 210,
                         "p_zip": {"z": 0, "i": 0, "p": 1}, "q_zip": {"z": 0, "i": 0, "p": 1}})
    neg = build_system(case_from_dict(data))
    runs = []
    for s in (frozen, neg):
        case = s.case
        sim = Simulator(s)
        add_scenario(sim, case, "case1-vref")
        runs.append(sim.run(8.0))
    a, b = runs
    d_a = a["G1.omega"] - a["G3.omega"]
    d_b = np.interp(a.t, b.t, b["G1.omega"] - b["G3.omega"])
    assert np.abs(d_a - d_b).max() < 0.05 * np.abs(d_a).max()
    assert np.ptp(a["WF.P"]) < 0.02


def test_small_signal_of_the_wind_system(wind):
    lm = linearize(wind, inputs=["WF.dp_wac", "WF.dq_wac", "G1.exc.vaux"],
                   outputs=["G1.omega - G3.omega", "branch:L7-8a.p", "bus7.angle - bus9.angle"])
    assert any(k.startswith("WF.") for k in lm.states)
    inter = electromechanical_modes(lm.modes(), fmin=0.3)[0]
    assert 0.5 < inter.frequency_hz < 0.8
    for j in range(3):
        res = dict(lm.residues(out=0, inp=j))
        r = min(res.items(), key=lambda kv: abs(kv[0] - inter.eigenvalue))[1]
        assert abs(r) > 1e-6       # every channel reaches the inter-area mode


def _bad(raw, mutate):
    data = copy.deepcopy(raw)
    mutate(data)
    with pytest.raises((CaseError, InitializationError)) as err:
        build_system(case_from_dict(data, "bad-wind.toml"))
    return str(err.value)


def test_bad_wind_data(raw):
    msg = _bad(raw, lambda d: d["wind_farm"][0].update({"wind_speed": 30.0}))
    assert "wind_farm WF" in msg and "wind_speed" in msg
    msg = _bad(raw, lambda d: d["wind_farm"][0].update({"units": 0}))
    assert "wind_farm" in msg and "units" in msg
    msg = _bad(raw, lambda d: d["wind_farm"][0].update({"bus": 99}))
    assert "wind_farm WF" in msg and "unknown bus 99" in msg
    msg = _bad(raw, lambda d: d["wind_farm"][0]["model"].update({"omega_min": 1.3}))
    assert "omega_min" in msg and "above omega_max" in msg
    msg = _bad(raw, lambda d: d["wind_farm"][0]["model"].update({"Xm": -1.0}))
    assert "field 'Xm'" in msg
    msg = _bad(raw, lambda d: d["wind_farm"][0].update({"wind_speed": 4.5}))
    assert "too low" in msg


def test_wind_time_series_moves_the_turbine():
    case = load_case("kundur-wind")
    sim = Simulator(build_system(case))
    add_scenario(sim, case, "wind-gust")
    res = sim.run(30.0)
    t = res.t
    wind = res["WF.wind"]
    assert wind[np.searchsorted(t, 5.0)] == 14.0 and wind[-1] == 11.0
    assert res["WF.beta"].max() > 0.5                          # pitch limits the gust
    lull = np.searchsorted(t, 17.9)
    assert res["WF.P"][lull] < 0.7 * res["WF.P"][0]              # heading for (9/12)^3 ~ 0.42 of rated
    assert res["WF.omega_r"][lull] < res["WF.omega_r"][0] - 0.05  # MPPT slows the rotor


def test_the_pf_command_reports_the_operating_point_simulations_start_from(wind):
    """`wadc pf kundur-wind` injects the farm at what its model gives at 12 m/s (it used to solve the network
    without it, G3 carrying the farm's 208 MW: 902 MW instead of 675), and lists the farm."""
    import json
    from typer.testing import CliRunner
    from wadc.cli import app
    r = CliRunner().invoke(app, ["pf", "kundur-wind", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    p = {g["id"]: g["p_mw"] for g in out["generators"]}
    assert p["G3"] == pytest.approx(wind.pf.gen_p[2] * 100, abs=1e-6)
    w = dict(zip(wind.signal_names, wind.w0))
    (farm,) = out["wind_farms"]
    assert farm["id"] == "WF" and farm["p_mw"] == pytest.approx(w["WF.P"] * 210, rel=1e-9)
    v = {b["bus"]: b["v_pu"] for b in out["buses"]}
    assert v[14] == pytest.approx(abs(wind.pf.V[wind.case.bus_index()[14]]), abs=1e-9)
