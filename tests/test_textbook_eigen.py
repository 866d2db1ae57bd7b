"""Eigenvalues of the textbook case against Kundur Table E12.3 and the known behaviour of its variants.

Reference values and tolerances: shared/reference/kundur_two_area.md, section 1 ("Published eigenvalues"):
frequencies within 2 %, inter-area damping within 0.015 and local-mode damping within 0.022 absolute
(modern tools give 0.080-0.092 for the local modes against the book's 0.072).
"""

import pytest

from wadc.analysis.linear import electromechanical_modes, linearize

TABLE_E12_3 = {  # mode: (frequency Hz, damping ratio)
    "inter-area": (0.545, 0.032),
    "area-1 local": (1.085, 0.072),
    "area-2 local": (1.117, 0.072),
}


def _classify(modes):
    out = {}
    for m in modes:
        top = [k.split(".")[0] for k, _ in m.dominant(4)]
        if m.frequency_hz < 0.8:
            out["inter-area"] = m
        elif set(top) <= {"G1", "G2"}:
            out["area-1 local"] = m
        elif set(top) <= {"G3", "G4"}:
            out["area-2 local"] = m
    return out


def test_manual_excitation_matches_table_e12_3(textbook):
    modes = _classify(electromechanical_modes(linearize(textbook("manual")).modes()))
    assert set(modes) == set(TABLE_E12_3)
    for name, (f, zeta) in TABLE_E12_3.items():
        m = modes[name]
        assert abs(m.frequency_hz - f) / f < 0.02, (name, m.frequency_hz)
        tol = 0.015 if name == "inter-area" else 0.022
        assert abs(m.damping_ratio - zeta) < tol, (name, m.damping_ratio)


def test_thyristor_exciter_destabilises_inter_area_mode(textbook):
    # reference: "about 0.61-0.63 Hz, zeta slightly below zero" for ST1A without PSS, with the 2 % on
    # frequencies it accepts for Table E12.3 (shared/reference/kundur_two_area.md); measured 0.6098 Hz
    modes = _classify(electromechanical_modes(linearize(textbook("st1a")).modes()))
    m = modes["inter-area"]
    assert 0.98 * 0.61 < m.frequency_hz < 1.02 * 0.63
    assert -0.03 < m.damping_ratio < 0.0


def test_pss_damps_every_electromechanical_mode(textbook):
    modes = electromechanical_modes(linearize(textbook("st1a-pss")).modes())
    assert len(modes) >= 3
    assert all(m.damping_ratio > 0.1 for m in modes)


@pytest.mark.parametrize("variant", ["dc1a", "st1a-tgr", "st1a-pss+governors"])
def test_every_variant_is_small_signal_analysable(textbook, variant):
    lm = linearize(textbook(variant))
    modes = electromechanical_modes(lm.modes(), fmin=0.3)
    assert 0.45 < modes[0].frequency_hz < 0.7
