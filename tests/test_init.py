"""Initialisation from the power flow must be a true equilibrium: max |dx/dt| below 1e-6 (issue 2)."""

import numpy as np
import pytest

VARIANTS = ["manual", "dc1a", "st1a", "st1a-tgr", "st1a-pss", "st1a-pss+governors", "dc1a+governors"]


@pytest.mark.parametrize("variant", VARIANTS)
def test_zero_derivatives_at_t0(textbook, variant):
    s = textbook(variant)
    r = s.rhs(s.z0())
    assert np.abs(r[:s.nx]).max() < 1e-6
    assert np.abs(r[s.nx:]).max() < 1e-8   # network current balance, pu


def test_flat_run_stays_flat(textbook):
    from wadc.sim.simulator import Simulator
    s = textbook("st1a-pss+governors")
    res = Simulator(s).run(2.0)
    assert np.abs(res.Z[-1] - res.Z[0]).max() < 1e-6
