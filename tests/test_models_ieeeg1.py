"""IEEEG1: parameter checks, and one turbine driving two machines (ANDES's syn and syn2) on the
kundur-textbook case: wiring, bases, the Jacobian against hand values, and every refusal named. The
side-by-side run against ANDES is tests/test_andes_crosscheck.py::test_ieeeg1_two_machines_agrees_with_andes."""

import copy
import tomllib
from importlib import resources

import numpy as np
import pytest

from wadc.case.loader import case_from_dict
from wadc.errors import CaseError, InitializationError
from wadc.models.governors import IEEEG1
from wadc.models.registry import MODELS
from wadc.sim.simulator import Simulator
from wadc.sim.system import build_system


def test_turbine_fractions_are_normalised_over_all_eight():
    v, problems = IEEEG1.validate({"K1": 0.3, "K3": 0.3, "K5": 0.2, "K7": 0.2, "T7": 0.0}, "G2.gov")
    assert problems == [] and MODELS["governor"]["IEEEG1"] is IEEEG1
    v, _ = IEEEG1.validate({"K1": 0.2, "K3": 0.6, "K4": 0.2}, "G2.gov")
    r = IEEEG1.row(v, {"Sn1Sn2": 1.5})
    assert abs(r[IEEEG1.col("K1n")] - 0.2) < 1e-12 and abs(r[IEEEG1.col("K4n")] - 0.2) < 1e-12
    assert r[IEEEG1.col("S12")] == 1.5 and IEEEG1.row(v, {})[IEEEG1.col("S12")] == 0.0
    _, problems = IEEEG1.validate({"K1": 0.0, "K3": 0.0, "K4": 1.0}, "G2.gov")
    assert "at least one high-pressure fraction must be > 0" in problems[0]
    _, problems = IEEEG1.validate({"UO": -0.2, "UC": 0.1}, "G2.gov")
    assert problems == ["G2.gov, field 'UC': 0.1 is above UO = -0.2"]


def _textbook() -> dict:
    text = (resources.files("wadc.case") / "data" / "kundur-textbook.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def _two_machine_case(split=None, **gov) -> dict:
    """kundur-textbook (constant Efd) with G1's IEEEG1 driving G1 and, from its low-pressure output, G2
    (rated 600 MVA against G1's 900, so that the output changes base). The fractions split as the
    machines' initial mechanical powers do (``split`` overrides the low-pressure share)."""
    raw = _textbook()
    gens = {g["id"]: g for g in raw["generator"]}
    gens["G2"]["mva_base"] = 600.0
    s0 = build_system(case_from_dict(copy.deepcopy(raw), "kundur-textbook"))
    tm1 = s0.w0[s0.input_slots["G1.tm"]]
    tm2 = s0.w0[s0.input_slots["G2.tm"]] * 600.0 / 900.0          # on G1's base
    lp = tm2 / (tm1 + tm2) if split is None else split
    gens["G1"]["governor"] = {"model": "IEEEG1", "K": 20.0, "T1": 0.5, "T2": 1.0, "T3": 0.1, "UO": 1.0, "UC": -1.0,
                              "PMAX": 5.0, "PMIN": 0.0, "T4": 0.3, "K1": 1.0 - lp, "T5": 7.0, "K3": 0.0,
                              "T6": 0.6, "K6": lp, "T7": 0.0, "syn2": "G2", **gov}
    return raw


def test_second_machine_is_driven_by_the_low_pressure_output():
    s = build_system(case_from_dict(_two_machine_case(), "two-machine"))
    assert s.coupled == {"G2": "G1"}
    gov = s.by_name["G1.gov"]
    assert s.by_name["G2"].inputs["tm"] == gov.output("tm2") and "G2.tm" not in s.input_slots
    assert np.abs(s.rhs(s.z0())).max() < 1e-10                       # at rest
    # the valve carries both machines' power, on G1's base
    p0 = s.x0[gov.state("p")]
    tm1, tm2 = s.w0[gov.output("tm")], s.w0[gov.output("tm2")]
    assert np.isclose(p0, tm1 + tm2 * 600.0 / 900.0, rtol=1e-12)
    # known Jacobian entries: d(d omega_G2/dt)/d(L6) = K6n Sn1/Sn2 / (2 H2); G1's row sees K1n through L4
    z = s.z0()
    row2, row1 = s.state_names.index("G2.omega"), s.state_names.index("G1.omega")
    h = 1e-6
    for state, row, expect in (("l6", row2, (tm2 * 600 / 900 / p0) * 1.5 / (2 * 6.5)),
                               ("l4", row1, (tm1 / p0) / (2 * 6.5)), ("l4", row2, 0.0)):
        zp = z.copy()
        zp[gov.state(state)] += h
        d = (s.rhs(zp)[row] - s.rhs(z)[row]) / h
        assert abs(d - expect) < 1e-6, (state, row, d, expect)
    pat = s.jacobian_pattern()
    cols = pat.ji[pat.jp[gov.state("l6")]:pat.jp[gov.state("l6") + 1]]
    assert row2 in cols                                              # the coupling is in the pattern
    # a step of the turbine's reference moves both machines; once the lags have settled the two outputs
    # split the valve position as the fractions do (the droop of the only governor takes the step back)
    sim = Simulator(s)
    sim.advance(0.5)
    sim.set("G1.gov.pref", s.w0[s.input_slots["G1.gov.pref"]] + 0.05)
    sim.advance(60.0)
    res = sim.results()
    assert np.abs(res["G1.gov.tm2"] - tm2).max() > 2e-3 and np.abs(res["G2.omega"] - 1).max() > 1e-4
    p_end = res["G1.gov.p"][-1]
    assert np.isclose(res["G1.gov.tm2"][-1], 1.5 * (tm2 * 600 / 900 / p0) * p_end, rtol=1e-3)
    assert np.isclose(res["G1.gov.tm"][-1], (tm1 / p0) * p_end, rtol=1e-3)


def test_parameter_change_keeps_the_second_machine_on_its_base():
    """A parameter change recomputes the derived constants with the same bases as the build (Sn1/Sn2):
    a change that rewrote every column with the machine's base alone would zero S12 (checked by hand)."""
    s = build_system(case_from_dict(_two_machine_case(), "two-machine"))
    sim = Simulator(s)
    col = s.by_name["G1.gov"].model.col("S12")
    sim.set_parameter("G1.gov", "T3", 0.2)
    P, r, _ = sim.parameter_cell("G1.gov", "T3")
    assert P[r, col] == 1.5
    res = sim.run(1.0)
    assert np.abs(res["G1.gov.tm2"] - res["G1.gov.tm2"][0]).max() < 1e-9      # still at rest


def test_two_machine_refusals_are_named():
    with pytest.raises(InitializationError, match=r"G1.gov: IEEEG1 splits its power 0.6000 : 0.4000"):
        build_system(case_from_dict(_two_machine_case(split=0.4), "two-machine"))
    raw = _two_machine_case()
    raw["generator"][0]["governor"].pop("syn2")
    with pytest.raises(InitializationError,
                       match=r"fractions K2 \+ K4 \+ K6 \+ K8 = 0\.\d+ of the total with no second machine"):
        build_system(case_from_dict(raw, "two-machine"))
    for target, why in (("G9", "must name another generator of the case"), ("G1", "names its own generator"),
                        (3.0, "must name another generator")):
        raw = _two_machine_case()
        raw["generator"][0]["governor"]["syn2"] = target
        with pytest.raises(CaseError, match=f"generator G1, governor, field 'syn2': {why}"):
            build_system(case_from_dict(raw, "two-machine"))
    raw = _two_machine_case()
    raw["generator"][1]["governor"] = {"model": "TGOV1"}
    with pytest.raises(CaseError, match="generator G2 has a governor of its own"):
        build_system(case_from_dict(raw, "two-machine"))
    raw = _two_machine_case()
    raw["generator"][2]["governor"] = dict(raw["generator"][0]["governor"])
    with pytest.raises(CaseError, match="generator G2 is already driven by generator G1"):
        build_system(case_from_dict(raw, "two-machine"))
