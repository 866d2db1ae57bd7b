"""EXAC1's rectifier regulation FEX(IN) (IEEE 421.5 AC1 / ANDES): the known corner values and continuity."""

import math

import numpy as np

from wadc.models.exciters import EXAC1, _exac1_efd, _fex


def test_fex_corner_values_and_continuity():
    assert _fex(-0.1) == 1.0 and _fex(0.0) == 1.0 and _fex(1.2) == 0.0
    assert math.isclose(_fex(0.2), 1 - 0.577 * 0.2)
    assert math.isclose(_fex(0.6), math.sqrt(0.75 - 0.36))
    assert math.isclose(_fex(0.9), 1.732 * 0.1)
    for corner in (0.433, 0.75, 1.0):       # the three pieces meet (to the 3-digit constants of the standard)
        assert abs(_fex(corner - 1e-9) - _fex(corner + 1e-9)) < 2e-3


def test_rectifier_output_rises_with_ve_so_init_has_one_root():
    ve = np.linspace(0.05, 5.0, 400)
    efd = np.array([_exac1_efd(v, 0.1 * 3.0) for v in ve])
    on = efd > 0                         # VE below KC XadIfd (IN > 1): the rectifier gives nothing
    assert on.sum() > 300 and np.all(efd[ve <= 0.3] == 0)
    assert np.all(np.diff(efd[on]) > 0)
    _, problems = EXAC1.validate({"VRMIN": 9.0}, "G3.exc")
    assert problems == ["G3.exc, field 'VRMIN': 9 is above VRMAX = 8"]
