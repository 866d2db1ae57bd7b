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


def test_the_row_metrics_of_a_run_on_traces_with_known_answers():
    """metrics_of (studies/paper.py) and the suite's control_effort (studies/evaluate.py) on a synthetic run:
    delta_31 = 10 deg sin(2 pi 0.5 t) e^(-0.1 t) after a 5 deg offset, so omega_31 is its derivative over
    omega_b; one wide-area channel at +0.08 pu for 2 s and one at -0.1 pu for 1 s."""
    import math
    from types import SimpleNamespace

    from wadc.control.loop import EpisodeLog
    from wadc.studies.evaluate import _effort
    from wadc.studies.paper import metrics_of
    wb = 2 * math.pi * 60
    t = np.arange(0.0, 10.0 + 1e-9, 1e-3)
    d31 = np.deg2rad(5.0 + 10.0 * np.sin(2 * np.pi * 0.5 * t) * np.exp(-0.1 * t))
    w31 = np.gradient(d31, t) / wb
    series = {"G1.delta": d31, "G3.delta": np.zeros_like(t), "G1.omega": 1 + w31, "G3.omega": np.ones_like(t)}

    class Results:          # the part of sim.results.Results that metrics_of reads
        system = SimpleNamespace(state_names=list(series))

        def __getitem__(self, name):
            return series[name]
    res = Results()
    res.t = t
    u = np.zeros((t.size, 2))
    u[(t >= 1) & (t < 3), 0] = 0.08
    u[(t >= 4) & (t < 5), 1] = -0.1
    log = EpisodeLog(t, ["a", "b"], u, u, np.zeros((t.size, 0)), [], {}, t)
    m = metrics_of(res, log, disturbance_end=0.0)
    swing = 10.0 * np.abs(np.sin(2 * np.pi * 0.5 * t) * np.exp(-0.1 * t))
    assert m["peak_delta31_deg"] == pytest.approx(swing.max(), rel=1e-6)       # from the initial angle
    assert m["peak_control_pu"] == pytest.approx(0.1)
    assert m["iae_omega31"] == pytest.approx(np.trapezoid(np.abs(w31), t), rel=1e-9)
    assert m["net_omega31"] == pytest.approx(abs(d31[-1] - d31[0]) / wb, rel=1e-4)
    assert m["frequency_hz"] == pytest.approx(0.5, abs=0.005)
    zeta = 0.1 / math.hypot(0.1, 2 * np.pi * 0.5)
    assert m["damping_ratio"] == pytest.approx(zeta, abs=0.003) and m["damping_agree"] is True
    assert _effort(log) == pytest.approx(0.08 ** 2 * 2.0 + 0.1 ** 2 * 1.0, rel=1e-3)      # pu^2 s
    assert _effort(EpisodeLog(t, [], np.zeros((t.size, 0)), np.zeros((t.size, 0)), u[:, :0], [], {}, t)) == 0.0
