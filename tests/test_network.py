"""Branch stamps with negative impedances and transformer charging, dense and CSR admittance matrices."""

import copy

import numpy as np

from wadc.case.loader import case_from_dict, load_case
from wadc.network.powerflow import solve_power_flow
from wadc.network.ybus import build_branches, build_ybus, build_ybus_sparse


def _raw():
    return load_case("kundur-textbook").model_dump(by_alias=True, exclude={"source", "variant"})


def test_series_compensation_is_the_net_reactance():
    """A line of x = 2a in series with a capacitor of x = -a (through a new bus) carries the same power
    flow as one line of x = a: same solution at every original bus."""
    raw = _raw()
    ref = solve_power_flow(case_from_dict(copy.deepcopy(raw), "ref"))
    comp = copy.deepcopy(raw)
    ln = next(x for x in comp["line"] if x["id"] == "L7-8a")
    mid = max(b["id"] for b in comp["bus"]) + 1
    comp["bus"].append({**next(b for b in comp["bus"] if b["id"] == ln["from"]), "id": mid, "name": "mid"})
    comp["line"].append({**ln, "id": "cap", "from": mid, "r": 0.0, "x": -ln["x"], "b": 0.0})
    # the line's charging stays at its original ends, as shunts
    comp["shunt"] += [{"bus": ln[end], "b_mvar": ln["b"] / 2 * raw["system"]["base_mva"]} for end in ("from", "to")]
    ln.update({"to": mid, "x": 2 * ln["x"], "b": 0.0})
    case = case_from_dict(comp, "compensated")
    pf = solve_power_flow(case)
    ids = [b.id for b in case.bus]
    V = pf.V[[ids.index(b) for b in ref.bus_ids]]
    assert np.abs(V - ref.V).max() < 1e-8


def test_transformer_charging_follows_matpower():
    raw = _raw()
    tr = raw["transformer"][0]
    tr.update({"b": 0.04, "ratio": 1.05, "phase_deg": 10.0})
    case = case_from_dict(raw, "x")
    br = build_branches(case)
    k = br.names.index(tr["id"])
    y = 1.0 / (complex(tr["r"], tr["x"]) * case.system.base_mva / (tr["mva_base"] or case.system.base_mva))
    t = 1.05 * np.exp(1j * np.deg2rad(10.0))
    assert np.isclose(br.yff[k], (y + 0.02j) / abs(t) ** 2)
    assert np.isclose(br.ytt[k], y + 0.02j)
    assert np.isclose(br.yft[k], -y / np.conj(t)) and np.isclose(br.ytf[k], -y / t)


def test_sparse_admittance_keeps_one_pattern():
    case = load_case("kundur-textbook")
    dense = build_ybus(case)
    Y = build_ybus_sparse(case)
    assert np.allclose(Y.toarray(), dense)
    br = build_branches(case)
    off = br.in_service.copy()
    off[0] = False
    Yo = br.stamp_sparse(len(case.bus), off)
    # a branch out of service keeps its entries (as zeros): the Jacobian pattern stays valid
    assert np.array_equal(Yo.indices, br.stamp_sparse(len(case.bus)).indices)
    assert np.allclose(Yo.toarray(), br.stamp(len(case.bus), off))
