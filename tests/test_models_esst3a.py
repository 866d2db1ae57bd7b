"""ESST3A's potential-source voltage VE and rectifier output VB against hand-computed values."""

import math

from wadc.models.exciters import ESST3A, _esst3a_vb


def test_potential_source_and_rectifier():
    # KP |V| alone: 4 x 1.02
    assert math.isclose(_esst3a_vb(4.0, 0.0, 0.0, 0.0, 0.0, 18.0, 1.02 + 0j, 0.5, 0.3, 0.7, 1.5), 4.08)
    # rotor frame with delta = pi/2: vd + j vq = V; V = 1, I = 1 (dq), KI = 0.5: |4 + j 0.5| 
    vb = _esst3a_vb(4.0, 0.0, 0.5, 0.0, 0.0, 18.0, 1.0 + 0j, 1.0, 0.0, math.pi / 2, 0.0)
    assert math.isclose(vb, math.hypot(4.0, 0.5))
    # VBMAX caps it; rectifier loading KC XadIfd / VE = 0.2 -> FEX = 1 - 0.577 * 0.2
    assert _esst3a_vb(4.0, 0.0, 0.0, 0.0, 0.0, 3.0, 1.0 + 0j, 0.0, 0.0, 0.0, 0.0) == 3.0
    vb = _esst3a_vb(4.0, 0.0, 0.0, 0.0, 0.4, 18.0, 1.0 + 0j, 0.0, 0.0, 0.0, 2.0)
    assert math.isclose(vb, 4.0 * (1 - 0.577 * 0.2))
    _, problems = ESST3A.validate({"VMMIN": 2.0}, "G1.exc")
    assert problems == ["G1.exc, field 'VMMIN': 2 is above VMMAX = 1"]
