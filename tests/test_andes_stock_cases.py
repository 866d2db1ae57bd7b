"""Stock cases of ANDES's own library, imported unmodified and simulated side by side with ANDES 2.0
(issue 11): each case's own disturbance (ANDES's Toggle / Fault, through the importer's ``andes-events``
scenario), ANDES at 1/120 s, wadc at its default 5 ms. Every machine's speed within 2 % of the largest
speed deviation and every rotor angle relative to the first machine within 1 deg.

Measured (the runs below, 2026-12-15, after the limiter rule of the model library): kundur_aw 0.015 % /
0.011 deg (EXDC2 exciters whose regulators reach their limits; 0.93 % / 0.42 deg before that rule),
kundur_exdc2_zero_tb 0.015 % / 0.011 deg (EXDC2 with TB = 0, the lead-lag a pass-through),
kundur_full.json 0.015 % / 0.011 deg (ANDES's JSON format), wecc_gencls 0.052 % / 0.015 deg (179 buses,
29 GENCLS), npcc 0.107 % / 0.167 deg (140 buses; GENROU, GENCLS, IEEEX1, TGOV1N; a trip and reclose),
kundur_gentrip 0.034 % / 0.047 deg on G2-G4 (its Line_11 trip islands G1, 700 MW lost: ANDES then
freezes G1, wadc lets it drift, so G1 is left out of the comparison; the loss-of-synchronism check
judges each island on its own, see docs/benchmarks.md).
The cases of ANDES's library that do not import, and why, are listed in docs/benchmarks.md.
"""

from __future__ import annotations

import numpy as np
import pytest

andes = pytest.importorskip("andes")

from wadc.case.loader import case_from_dict  # noqa: E402
from wadc.io.andes_import import import_andes  # noqa: E402
from wadc.sim.scenario import add_scenario  # noqa: E402
from wadc.sim.simulator import Simulator  # noqa: E402
from wadc.sim.system import build_system  # noqa: E402


def _side_by_side(path: str, t_end: float, islanded: int = 0) -> tuple[float, float, int]:
    """(max speed difference / largest speed deviation, max relative-angle difference in deg, machines
    compared); the first ``islanded`` machines are left out of the comparison (islanded by the case's event
    they drift freely in wadc, while ANDES freezes them)."""
    andes.config_logger(stream_level=40)
    ss = andes.load(andes.get_case(path), no_output=True, default_config=True)
    ss.PFlow.run()
    ss.TDS.config.tf = t_end
    ss.TDS.config.tstep = 1 / 120
    ss.TDS.config.no_tqdm = 1
    ss.TDS.run()
    ts = ss.dae.ts
    assert ts.t[-1] >= t_end - 1e-6, f"ANDES stopped at {ts.t[-1]} s"
    names, om, de = [], [], []
    for model in (ss.GENROU, ss.GENCLS):
        if model.n:
            names += list(model.name.v)
            om.append(ts.x[:, model.omega.a])
            de.append(ts.x[:, model.delta.a])
    names, om, de = names[islanded:], np.hstack(om)[:, islanded:], np.hstack(de)[:, islanded:]

    raw = import_andes(andes.get_case(path))         # unmodified: the importer refuses what it cannot map
    system = build_system(case_from_dict(raw, path))
    sim = Simulator(system)      # an islanded machine is not judged against the rest (its own island)
    add_scenario(sim, system.case, "andes-events")
    res = sim.run(t_end)
    w = np.column_stack([np.interp(ts.t, res.t, res[f"{g}.omega"]) for g in names])
    d = np.column_stack([np.interp(ts.t, res.t, res[f"{g}.delta"]) for g in names])
    peak = np.abs(om - 1).max()
    assert peak > 1e-4, "the disturbance must move the machines for the comparison to mean anything"
    return (np.abs(w - om).max() / peak, np.degrees(np.abs((d - d[:, :1]) - (de - de[:, :1])).max()),
            len(names))


# per case: (speed, angle) bounds at about 3x the values measured on 2026-12-15 (module docstring), so a
# regression far inside issue 10's 2 % / 1 deg targets still fails; the targets are asserted as well
@pytest.mark.parametrize("path, t_end, machines, islanded, bound", [
    ("kundur/kundur_aw.xlsx", 8.0, 4, 0, (5e-4, 0.035)),
    ("kundur/kundur_exdc2_zero_tb.xlsx", 8.0, 4, 0, (5e-4, 0.035)),
    ("kundur/kundur_full.json", 8.0, 4, 0, (5e-4, 0.035)),
    ("kundur/kundur_gentrip.xlsx", 8.0, 3, 1, (1e-3, 0.15)),
    ("wecc/wecc_gencls.xlsx", 4.0, 29, 0, (1.5e-3, 0.05)),
    ("npcc/npcc.xlsx", 4.0, 48, 0, (3.5e-3, 0.5)),
])
def test_stock_case_agrees_with_andes(path, t_end, machines, islanded, bound):
    speed, angle, n = _side_by_side(path, t_end, islanded)
    assert n == machines
    assert speed < min(0.02, bound[0]), f"{path}: speeds differ by {100 * speed:.3f} % of the peak deviation"
    assert angle < min(1.0, bound[1]), f"{path}: rotor angles differ by {angle:.4f} deg"
