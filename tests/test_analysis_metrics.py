"""IAE, net transit and the one-signed test (analysis/metrics.py) on signals with known integrals."""
import math

import numpy as np
import pytest

from wadc.analysis.metrics import iae, net_transit, one_signed


def test_a_damped_swing_on_a_drift_that_never_crosses_zero_has_iae_equal_to_its_net_transit():
    # x = 1 + 0.5 e^-t sin(2 pi t) > 0 on [0, 10]: both integrals are 10 + 0.5 w (1 - e^-10) / (1 + w^2)
    w = 2 * math.pi
    t = np.linspace(0.0, 10.0, 200_001)
    x = 1 + 0.5 * np.exp(-t) * np.sin(w * t)
    exact = 10 + 0.5 * w * (1 - math.exp(-10)) / (1 + w * w)
    assert iae(t, x) == pytest.approx(exact, rel=1e-8) and net_transit(t, -x) == pytest.approx(exact, rel=1e-8)
    assert one_signed(iae(t, x), net_transit(t, x), 0.01)


def test_a_swing_through_zero_is_not_one_signed():
    # x = sin(2 pi t) + 0.1 on [0, 1]: net 0.1; |x| integrates to 0.1 - 2 x (the integral over x < 0)
    t = np.linspace(0.0, 1.0, 200_001)
    x = np.sin(2 * math.pi * t) + 0.1
    a = math.asin(0.1) / (2 * math.pi)                 # x < 0 on (0.5 + a, 1 - a)
    neg = (1 - a) - (0.5 + a)
    exact = 0.1 + 2 * math.cos(2 * math.pi * a) / math.pi - 0.2 * neg
    assert net_transit(t, x) == pytest.approx(0.1, rel=1e-8)
    assert iae(t, x) == pytest.approx(exact, rel=1e-6)
    assert not one_signed(iae(t, x), net_transit(t, x), 0.01)
    assert not one_signed(iae(t, x), math.nan, 0.01)


def test_a_repeated_switching_instant_adds_no_area():
    # a step recorded before and after at t = 1: x = 1 then 3, integral 1 + 3 = 4
    t = np.array([0.0, 1.0, 1.0, 2.0])
    x = np.array([1.0, 1.0, 3.0, 3.0])
    assert iae(t, x) == pytest.approx(4.0) and net_transit(t, x) == pytest.approx(4.0)
