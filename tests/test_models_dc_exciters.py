"""IEEET1 and ESDC2A parameter handling: VRMAX = 0 means no upper limit (999), as in ANDES and PSS/E."""

from wadc.models.exciters import ESDC2A, IEEET1
from wadc.models.registry import MODELS


def test_vrmax_zero_means_no_limit_and_real_limits_pass_through():
    for cls in (IEEET1, ESDC2A):
        v, problems = cls.validate({"VRMAX": 0.0, "VRMIN": -5.0}, "G1.exc")
        assert problems == []
        row = cls.row(v, {})
        assert row[cls.col("VRMAX")] == 999.0 and row[cls.col("VRMIN")] == -5.0
        v, _ = cls.validate({"VRMAX": 4.0}, "G1.exc")
        assert cls.row(v, {})[cls.col("VRMAX")] == 4.0
        assert MODELS["exciter"][cls.name] is cls


def test_ieeet1_has_no_lead_lag_and_fixed_limits_esdc2a_scales_them():
    v, _ = IEEET1.validate({}, "G1.exc")
    r = IEEET1.row(v, {})
    assert r[IEEET1.col("TB")] == 0.0 and r[IEEET1.col("TC")] == 0.0 and r[IEEET1.col("vt_limits")] == 0.0
    v, _ = ESDC2A.validate({"KF": 0.07, "TF1": 2.0}, "G1.exc")
    r = ESDC2A.row(v, {})
    assert r[ESDC2A.col("vt_limits")] == 1.0 and r[ESDC2A.col("KF")] == 0.07 and r[ESDC2A.col("TF")] == 2.0
    assert r[ESDC2A.col("omega_mult")] == 0.0


def test_inverted_limits_are_named():
    for cls in (IEEET1, ESDC2A):
        _, problems = cls.validate({"VRMAX": 1.0, "VRMIN": 2.0}, "G7.exc")
        assert problems == ["G7.exc, field 'VRMIN': 2 is above VRMAX = 1"]
        _, problems = cls.validate({"VRMAX": 0.0, "VRMIN": 2.0}, "G7.exc")   # 999 then: fine
        assert problems == []
