"""Damping estimates that cannot get the sign wrong (issue 7, item 2): matrix pencil with energy-based mode
selection and drift clusters, cross-checked by the log decrement of successive extrema.

Synthetic signals have known answers: y = sum A_k exp(sigma_k t) cos(omega_k t + phi_k) with
sigma_k = -zeta_k omega_k / sqrt(1 - zeta_k^2). The estimator that came before (matrix pencil minus the
last sample, amplitude at the window start as the ranking) gets the local-mode, energy-ranking, chirp and
case-2 tests wrong: 0.15 at 1.3 Hz, 0.15, 0.037 and +0.0225 respectively.
"""

import json
import math

import numpy as np
import pytest

from wadc.analysis.damping import estimate_damping, log_decrement, settling_time
from wadc.analysis.linear import electromechanical_modes, linearize
from wadc.sim.events import InputPulse
from wadc.sim.simulator import Simulator


def swing(zeta, f, t, amp=1.0, phase=0.0):
    w = 2 * math.pi * f
    return amp * np.exp(-zeta * w / math.sqrt(1 - zeta ** 2) * t) * np.cos(w * t + phase)


T = np.arange(0.0, 20.0, 0.01)


def both(e, zeta, f=None, tol=0.003):
    assert e.method == "matrix-pencil"
    assert e.zeta == pytest.approx(zeta, abs=tol)
    assert e.zeta_peaks == pytest.approx(zeta, abs=tol)
    if f is not None:
        assert e.frequency_hz == pytest.approx(f, abs=0.005)
        assert e.frequency_peaks_hz == pytest.approx(f, abs=0.01)
    assert e.agree is True


def test_growing_oscillation_is_negatively_damped():
    e = estimate_damping(T, swing(-0.02, 0.55, T))
    both(e, -0.02, 0.55, tol=0.001)
    assert e.zeta < 0 and e.zeta_peaks < 0
    assert e.n_peaks >= 18 and e.window == (0.0, pytest.approx(19.99))


@pytest.mark.parametrize("t_end", [8.0, 8.5, 9.25])       # at a peak, at a trough, at a zero crossing
def test_growing_signal_truncated_mid_swing(t_end):
    t = np.arange(0.0, t_end + 1e-9, 0.01)
    y = 0.3 + swing(-0.03, 0.5, t) + 0.01 * np.random.default_rng(1).standard_normal(t.size)
    both(estimate_damping(t, y), -0.03, 0.5)


def test_energy_not_initial_amplitude_picks_the_mode():
    # the 0.6 Hz mode starts 1.5x larger but decays within a few seconds; the 0.5 Hz one carries the window
    y = swing(0.02, 0.5, T) + swing(0.15, 0.6, T, amp=1.5, phase=0.5)
    both(estimate_damping(T, y), 0.02, 0.5)


@pytest.mark.parametrize("band", [(0.2, 0.9), (0.2, 1.5)])
def test_local_mode_on_top_of_the_inter_area_swing(band):
    # a 1.3 Hz local mode twice as large at the start: inside the wider band, but with less energy
    y = swing(0.05, 0.55, T) + swing(0.2, 1.3, T, amp=2.0, phase=1.0)
    e = estimate_damping(T, y, band=band)
    assert e.zeta == pytest.approx(0.05, abs=0.002) and e.frequency_hz == pytest.approx(0.55, abs=0.002)
    assert e.zeta_peaks == pytest.approx(0.05, abs=0.005) and e.agree


def test_frequency_drift_is_one_swing_with_its_envelope():
    # chirp 0.65 -> 0.50 Hz under the known envelope exp(-0.05 t): the pencil splits it into several poles
    sigma, f0, f1 = -0.05, 0.65, 0.5
    y = np.exp(sigma * T) * np.cos(2 * math.pi * (f0 * T + (f1 - f0) * T ** 2 / (2 * T[-1])))
    e = estimate_damping(T, y)
    assert any("taken as one swing" in n for n in e.notes)
    for zeta, f in ((e.zeta, e.frequency_hz), (e.zeta_peaks, e.frequency_peaks_hz)):
        assert f1 < f < f0
        w = 2 * math.pi * f
        assert -zeta * w / math.sqrt(1 - zeta ** 2) == pytest.approx(sigma, rel=0.1)
    assert e.agree


def test_noise():
    y = swing(0.05, 0.55, T) + 0.05 * np.random.default_rng(0).standard_normal(T.size)
    both(estimate_damping(T, y), 0.05, 0.55)


def test_offset_and_slow_trend():
    y = 0.5 + 0.05 * T - 0.8 * np.exp(-T / 6.0) + swing(0.05, 0.55, T)
    both(estimate_damping(T, y), 0.05, 0.55)


def test_window_selection():
    y = np.where(T < 5.0, 0.0, swing(0.08, 0.6, T - 5.0))
    e = estimate_damping(T, y, t_start=5.0, t_end=15.0)
    assert e.window == (pytest.approx(5.0), pytest.approx(15.0))
    both(e, 0.08, 0.6)
    d = json.loads(json.dumps(e.to_dict()))
    assert d["zeta"] == e.zeta and d["method"] == "matrix-pencil" and d["window"] == list(e.window)


def test_disagreement_is_flagged_with_both_values():
    # the two methods differ by a few 1e-3 on a noisy swing; a tolerance tighter than that must flag it
    y = swing(0.05, 0.55, T) + 0.05 * np.random.default_rng(0).standard_normal(T.size)
    e = estimate_damping(T, y, atol=1e-5, rtol=0.0)
    assert e.agree is False and math.isfinite(e.zeta) and math.isfinite(e.zeta_peaks)
    assert e.zeta != e.zeta_peaks and e.method == "matrix-pencil"
    assert any("disagree" in n for n in e.notes) and "1e-05" in e.tolerance


def test_log_decrement_per_cycle():
    pk = log_decrement(T, swing(0.1, 0.6, T))
    assert pk.zeta == pytest.approx(0.1, abs=0.002)
    assert np.median(pk.zeta_cycles) == pytest.approx(0.1, abs=0.001)


@pytest.mark.parametrize("y,reason", [
    (np.exp(-T), "no oscillatory mode"),
    (np.random.default_rng(0).standard_normal(T.size), "no oscillat"),
    (np.ones_like(T), "constant"),
    # a 1.5 Hz local swing with a 1 % wiggle in the band: too little of the signal to call it the swing
    (swing(0.02, 1.5, T) + 0.01 * swing(0.05, 0.5, T), "no significant oscillation in band"),
])
def test_no_oscillation_gives_nan_and_a_reason(y, reason):
    e = estimate_damping(T, y)
    assert math.isnan(e.zeta) and e.method == "none" and e.agree is None
    assert any(reason in n for n in e.notes), e.notes


def test_short_window_and_bad_input():
    e = estimate_damping(T[:5], np.sin(T[:5]))
    assert math.isnan(e.zeta) and any("too short" in n for n in e.notes)
    e = estimate_damping(T, swing(0.05, 0.55, T), t_end=2.0)          # 1.1 cycles
    assert math.isnan(e.zeta) and any("at least 1.5 are needed" in n for n in e.notes), e.notes
    with pytest.raises(ValueError, match="equal length"):
        estimate_damping(T, T[:-1])
    with pytest.raises(ValueError, match="non-finite"):
        estimate_damping(T, np.full(T.size, np.nan))
    with pytest.raises(ValueError, match="band"):
        estimate_damping(T, np.sin(T), band=(0.9, 0.2))


def test_linear_run_against_the_eigenvalue(textbook):
    s = textbook("manual")
    inter = electromechanical_modes(linearize(s).modes())[0]
    sim = Simulator(s)
    sim.add(InputPulse("G1.efd", 0.05, 1.0, 0.1))
    res = sim.run(16.0)
    e = estimate_damping(res.t, res["G1.omega"] - res["G3.omega"], t_start=1.5)
    both(e, inter.damping_ratio, inter.frequency_hz, tol=0.005)


def test_settling_time_known_answers():
    t = np.arange(0.0, 10.0, 0.001)
    # first order: within 2 % of the final value once exp(-t) < 0.02, t = ln 50
    assert settling_time(t, 1 - np.exp(-t), 0.0) == pytest.approx(math.log(50), abs=0.01)
    assert settling_time(t, 1 - np.exp(-t), 1.0) == pytest.approx(math.log(50) - 1, abs=0.01)
    # a swing that persists (or grows) to the end has not settled, whatever the last sample is
    assert settling_time(t, swing(-0.02, 0.6, t), 0.0) == math.inf
    assert settling_time(t, swing(0.01, 0.6, t), 0.0) == math.inf
    assert settling_time(t, np.zeros_like(t), 0.0) == 0.0


@pytest.fixture(scope="module")
def case2_none():
    from wadc.studies.paper import Study
    return Study().run("case2-fault", "none")


def test_case2_without_control_is_negatively_damped_by_both_methods(case2_none):
    """Kundur-wind, 300 ms fault at bus 13, no PSS and no wide-area control: the omega_31 peaks grow.

    Reference: the least-squares growth of the raw peaks and of the raw troughs (zeta about -0.013 and
    -0.008), averaged; the linearised inter-area mode of this system is -0.0055.
    """
    r = case2_none
    m = r.metrics
    assert m["damping_method"] == "matrix-pencil" and m["damping_agree"] is True
    assert m["damping_ratio"] < 0 and m["damping_ratio_peaks"] < 0
    t, w = r.results.t, r.results["G1.omega"] - r.results["G3.omega"]
    keep = t >= 1.8
    t, w = t[keep], w[keep]
    ref = []
    for sgn in (1, -1):
        i = np.flatnonzero((sgn * w[1:-1] > sgn * w[:-2]) & (sgn * w[1:-1] >= sgn * w[2:])) + 1
        s = np.polyfit(t[i], np.log(sgn * w[i]), 1)[0]
        ref.append(-s / math.hypot(s, 2 * math.pi / np.mean(np.diff(t[i]))))
    assert all(z < 0 for z in ref)
    for z in (m["damping_ratio"], m["damping_ratio_peaks"]):
        assert z == pytest.approx(np.mean(ref), abs=0.004)     # the two raw fits lie 0.0025 either side of it
    assert 0.5 < m["frequency_hz"] < 0.65
    assert m["settling_time_s"] == math.inf and m["settled"] is False


def test_the_two_methods_must_agree_in_sign_as_well_as_in_value(monkeypatch):
    """The agreement rule (|dzeta| <= ATOL + RTOL max|zeta|, same sign unless both within ATOL / 2 of 0), with
    the log decrement replaced so that its answer is known. A swing of zeta 0.006 against a log decrement of
    +0.003 agrees; against -0.003 (a growing swing), as close in value, it does not, on the sign alone, and
    the notes say so; far in value it does not either. At 0.002 against -0.002 both are within ATOL / 2 of 0
    and agree."""
    import wadc.analysis.damping as D
    t = np.arange(0.0, 12.0, 1 / 60)

    def estimate(zeta, peaks):
        y = np.exp(-zeta * 2 * np.pi * 0.6 * t) * np.cos(2 * np.pi * 0.6 * t)
        monkeypatch.setattr(D, "log_decrement", lambda *a, **k: D.PeakDecrement(peaks, 0.6, 0.0, 10, ()))
        est = D.estimate_damping(t, y)
        assert est.zeta_pencil == pytest.approx(zeta, abs=2e-4)
        return est
    assert (D.ATOL, D.RTOL) == (0.01, 0.25)          # the cases below sit either side of these
    assert estimate(0.006, 0.003).agree is True
    flipped = estimate(0.006, -0.003)
    assert flipped.agree is False and any("disagree" in n for n in flipped.notes)
    assert estimate(0.006, 0.03).agree is False
    assert estimate(0.002, -0.002).agree is True
