"""IEEEG1 parameter checks: a second machine's (low-pressure) fractions and bad limits are named."""

from wadc.models.governors import IEEEG1
from wadc.models.registry import MODELS


def test_turbine_fractions_are_normalised_and_second_machine_refused():
    v, problems = IEEEG1.validate({"K1": 0.3, "K3": 0.3, "K5": 0.2, "K7": 0.2, "T7": 0.0}, "G2.gov")
    assert problems == [] and MODELS["governor"]["IEEEG1"] is IEEEG1
    v, _ = IEEEG1.validate({"K1": 0.2, "K3": 0.6}, "G2.gov")
    r = IEEEG1.row(v, {})
    assert abs(r[IEEEG1.col("K1n")] - 0.25) < 1e-12 and abs(r[IEEEG1.col("K3n")] - 0.75) < 1e-12
    _, problems = IEEEG1.validate({"K4": 0.3}, "G2.gov")
    assert problems == [("G2.gov, field 'K4': low-pressure fractions drive a second machine, which is not "
                         "supported (must be 0, got 0.3)")]
    _, problems = IEEEG1.validate({"K1": 0.0, "K3": 0.0}, "G2.gov")
    assert "at least one turbine fraction must be > 0" in problems[0]
    _, problems = IEEEG1.validate({"UO": -0.2, "UC": 0.1}, "G2.gov")
    assert problems == ["G2.gov, field 'UC': 0.1 is above UO = -0.2"]
