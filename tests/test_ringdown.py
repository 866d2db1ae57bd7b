"""Damping from a simulated ringdown (matrix pencil) agrees with the eigenvalues within 0.01 (issue 2)."""

import numpy as np
import pytest

from wadc.analysis.linear import electromechanical_modes, linearize
from wadc.analysis.ringdown import dominant_mode, matrix_pencil
from wadc.sim.events import InputPulse
from wadc.sim.simulator import Simulator


def test_matrix_pencil_recovers_synthetic_modes():
    t = np.arange(0, 20, 0.01)
    y = 1.0 * np.exp(-0.2 * t) * np.cos(2 * np.pi * 0.6 * t) + 0.3 * np.exp(-0.6 * t) * np.sin(2 * np.pi * 1.2 * t)
    modes = matrix_pencil(t, y, order=4, detrend=False)
    f = sorted(m.frequency_hz for m in modes)
    assert np.allclose(f, [0.6, 1.2], atol=1e-4)
    m = dominant_mode(t, y, detrend=False)
    assert abs(m.eigenvalue.real + 0.2) < 1e-4


@pytest.mark.parametrize("variant,signal", [("manual", "G1.efd"), ("dc1a", "G1.exc.vref")])
def test_ringdown_damping_matches_eigenvalues(textbook, variant, signal):
    s = textbook(variant)
    inter = electromechanical_modes(linearize(s).modes())[0]
    sim = Simulator(s)
    sim.add(InputPulse(signal, 0.05, 1.0, 0.1))
    res = sim.run(21.0)
    keep = res.t >= 1.5
    m = dominant_mode(res.t[keep], (res["G1.omega"] - res["G3.omega"])[keep], fmax=0.8)
    assert abs(m.frequency_hz - inter.frequency_hz) < 0.005
    assert abs(m.damping_ratio - inter.damping_ratio) < 0.01                   # issue 2's acceptance
    # and relative to the mode's own damping (dc1a's is 0.0147, where 0.01 alone is 68 %): measured within
    # 9e-6 (0.06 %) on both variants, session 13
    assert abs(m.damping_ratio - inter.damping_ratio) < 0.05 * inter.damping_ratio


def test_dominant_mode_is_the_one_with_most_energy_in_the_window():
    # 0.6 Hz starts 1.5x larger but decays fast; 0.5 Hz carries the window (issue 7)
    t = np.arange(0, 20, 0.02)
    y = np.exp(-0.063 * t) * np.cos(2 * np.pi * 0.5 * t) + 1.5 * np.exp(-0.572 * t) * np.cos(2 * np.pi * 0.6 * t + 0.5)
    m = dominant_mode(t, y, fmin=0.2, fmax=0.9)
    assert abs(m.frequency_hz - 0.5) < 1e-3 and abs(m.eigenvalue.real + 0.063) < 1e-3
    modes = matrix_pencil(t, y)
    assert modes[0].energy > modes[1].energy and modes[1].amplitude > modes[0].amplitude
