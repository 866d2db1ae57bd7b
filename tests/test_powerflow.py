"""Power flow of Kundur's Example 12.6 against the published solution.

Reference: shared/reference/kundur_two_area.md, section 1 (Kundur 1994, Example 12.6, with G3 at -6.8 deg).
Tolerance from the issue: 0.002 pu and 0.1 deg.
"""

import numpy as np
import pytest

from wadc.case.loader import case_from_dict, load_case
from wadc.errors import PowerFlowError
from wadc.network.powerflow import solve_power_flow

PUBLISHED = {  # bus: (V pu, angle deg)
    1: (1.03, 20.2), 2: (1.01, 10.5), 3: (1.03, -6.8), 4: (1.01, -17.0),
    5: (1.0065, 13.81), 6: (0.9781, 3.72), 7: (0.9610, -4.69), 8: (0.9486, -18.56),
    9: (0.9714, -32.15), 10: (0.9835, -23.74), 11: (1.0083, -13.43),
}
PUBLISHED_GEN = {"G1": (700, 185), "G2": (700, 235), "G3": (719, 176), "G4": (700, 202)}


def test_bus_voltages_match_kundur():
    pf = solve_power_flow(load_case("kundur-textbook"))
    for bus, (v, a) in PUBLISHED.items():
        k = pf.bus_ids.index(bus)
        assert abs(pf.vm[k] - v) < 0.002, bus
        assert abs(pf.va_deg[k] - a) < 0.1, bus


def test_generator_outputs_match_kundur():
    case = load_case("kundur-textbook")
    pf = solve_power_flow(case)
    for g, p, q in zip(case.generator, pf.gen_p * 100, pf.gen_q * 100):
        p_ref, q_ref = PUBLISHED_GEN[g.id]
        assert abs(p - p_ref) < 1.0 and abs(q - q_ref) < 1.5, (g.id, p, q)
    # area 1 exports about 400 MW: flow on the two 7-8 circuits
    V = pf.V
    from wadc.network.ybus import build_branches
    br = build_branches(case)
    sf, _ = br.flows(V)
    tie = sum(sf[br.index(n)].real for n in ("L7-8a", "L7-8b")) * 100
    assert 380 < tie < 420


def test_reactive_limits_switch_pv_to_pq():
    raw = load_case("kundur-textbook").model_dump(by_alias=True, exclude={"source", "variant"})
    raw["generator"][0]["q_max_mvar"] = 100.0   # G1 needs 185 Mvar
    pf = solve_power_flow(case_from_dict(raw))
    assert abs(pf.gen_q[0] * 100 - 100.0) < 1e-6
    assert pf.vm[0] < 1.03


def test_non_convergence_names_the_bus():
    raw = load_case("kundur-textbook").model_dump(by_alias=True, exclude={"source", "variant"})
    raw["load"][1]["p_mw"] = 20000.0   # impossible transfer
    with pytest.raises(PowerFlowError) as err:
        solve_power_flow(case_from_dict(raw))
    assert "bus" in str(err.value) and "iterations" in str(err.value)
    assert np.isfinite(err.value.iterations) and "negative resistance" not in str(err.value)
    raw["load"][1]["p_mw"] = 967.0
    raw["line"][0]["r"] = -0.5                  # accepted (equivalent circuits have them), but named on failure
    with pytest.raises(PowerFlowError, match=r"branches with negative resistance: L5-6\)"):
        solve_power_flow(case_from_dict(raw))


def test_a_case_with_wind_farms_is_not_solved_without_them():
    """The network power flow alone would leave the farm out (G3 902 MW instead of 675 MW): refused."""
    from wadc.errors import CaseError
    from wadc.sim.system import build_system, case_power_flow
    case = load_case("kundur-wind")
    with pytest.raises(CaseError, match="case_power_flow"):
        solve_power_flow(case)
    pf, farms = case_power_flow(case)
    assert abs(pf.gen_p[2] * 100 - 675) < 1.0 and abs(farms["WF"].real * case.wind_farm[0].mva_base - 208) < 1.0
    with pytest.raises(ValueError, match="wind farms"):
        build_system(case, pf)
