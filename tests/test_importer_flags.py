"""The ANDES importer honours in-service flags, reads metadata sheets and reports what it cannot map.

Stock ANDES cases (``andes.get_case``), modified through ANDES itself and written back as xlsx, so the
flags are exactly what ANDES reads. The side-by-side test runs ANDES on the same file: a disabled
Toggle or Fault imported as an event, or a disabled exciter/governor imported as active, changes the
trajectories far beyond the tolerance (5 % of the peak speed deviation, as in test_andes_crosscheck).
"""

import numpy as np
import pytest

andes = pytest.importorskip("andes")

from andes.io import xlsx  # noqa: E402

from wadc.case.loader import case_from_dict, load_case  # noqa: E402
from wadc.errors import CaseError  # noqa: E402
from wadc.io.andes_import import import_andes  # noqa: E402

pytestmark = pytest.mark.andes
T_END = 5.0


def _modified_kundur(tmp_path, on: bool):
    """kundur_full with a second, disabled fault; its Toggle (line trip at 2 s), G1's exciter, G2's
    governor and one load switched by ``on``."""
    andes.config_logger(stream_level=40)
    ss = andes.load(andes.get_case("kundur/kundur_full.xlsx"), setup=False, no_output=True, default_config=True)
    ss.add("Fault", {"bus": 8, "tf": 1.0, "tc": 1.1, "xf": 1e-4, "rf": 0.0})
    ss.add("Fault", {"bus": 7, "tf": 1.5, "tc": 1.6, "xf": 1e-4, "rf": 0.0, "u": 0})
    u = 1 if on else 0
    ss.Toggle.u.v[0] = u
    ss.EXDC2.u.v[0] = u
    ss.TGOV1.u.v[1] = u
    path = tmp_path / f"kundur_{'on' if on else 'off'}.xlsx"
    xlsx.write(ss, str(path), overwrite=True)
    return path, ss


def test_disabled_devices_and_events_are_left_out(tmp_path):
    path, ss = _modified_kundur(tmp_path, on=False)
    raw = import_andes(path)
    events = raw["scenarios"]["andes-events"]["events"]
    assert events == [{"type": "bus_fault", "bus": 8, "t_on": 1.0, "t_off": 1.1, "r": 0.0, "x": 1e-4}]
    g1, g2 = raw["generator"][0], raw["generator"][1]
    assert "exciter" not in g1 and "governor" in g1
    assert "governor" not in g2 and "exciter" in g2
    desc = raw["system"]["description"]
    for name in ("Toggle", "Fault", "EXDC2", "TGOV1"):
        assert name in desc, desc
    # the same file with the flags on imports them all: the flags, not the file, made the difference
    raw_on = import_andes(_modified_kundur(tmp_path, on=True)[0])
    assert [e["type"] for e in raw_on["scenarios"]["andes-events"]["events"]] == ["branch_trip", "bus_fault"]
    assert all("exciter" in g and "governor" in g for g in raw_on["generator"])


def test_disabled_flags_side_by_side_with_andes(tmp_path):
    from wadc.sim.scenario import add_scenario
    from wadc.sim.simulator import Simulator
    from wadc.sim.system import build_system
    path, _ = _modified_kundur(tmp_path, on=False)
    ss = andes.load(str(path), no_output=True, default_config=True)
    ss.PFlow.run()
    ss.TDS.config.tf = T_END
    ss.TDS.config.tstep = 1 / 120
    ss.TDS.config.no_tqdm = 1
    ss.TDS.run()
    om = ss.dae.ts.x[:, ss.GENROU.omega.a]
    s = build_system(case_from_dict(import_andes(path), str(path)))
    sim = Simulator(s)
    add_scenario(sim, s.case, "andes-events")
    res = sim.run(T_END)
    w = np.column_stack([np.interp(ss.dae.ts.t, res.t, res[f"{g}.omega"]) for g in ss.GENROU.name.v])
    assert np.abs(w - om).max() < 0.05 * np.abs(om - 1).max()


def test_metadata_sheet_is_read():
    raw = import_andes(andes.get_case("smib/SMIB.xlsx"))
    case = case_from_dict(raw, "SMIB")
    # the machine and the infinite bus (a large GENCLS on the slack)
    assert len(case.generator) == 2 and sum(g.slack for g in case.generator) == 1
    assert raw["scenarios"]["andes-events"]["events"][0]["type"] == "bus_fault"


def test_unsupported_models_listed_once_and_skipped_on_request():
    """pjm5bus: four TG2 governors (no wadc model) listed once with their count and meaning; skipped on
    request, and its loads numbered like its machines (PQ 0 and GENROU 0) get distinct names."""
    path = andes.get_case("5bus/pjm5bus.xlsx")
    with pytest.raises(CaseError) as err:
        import_andes(path)
    msg = str(err.value)
    assert msg.count("ANDES model TG2 (4 devices)") == 1 and "constant mechanical power" in msg
    assert "--skip-unsupported" in msg and msg.count("ANDES model") == 1
    raw = import_andes(path, skip_unsupported=True)
    assert not any("governor" in g for g in raw["generator"])
    assert "TG2 x4" in raw["system"]["description"]
    ids = [g["id"] for g in raw["generator"]] + [ld["id"] for ld in raw["load"]]
    assert len(ids) == len(set(ids)) and "PQ_0" in ids
    case_from_dict(raw, "pjm5bus")


def test_an_event_wadc_cannot_apply_is_refused_not_dropped():
    """kundur_motor: a Toggle switches the (disabled) Motor5 on at 2 s; wadc has no motor model, and
    dropping the event silently would change the study. Refused with the event named; imported without
    it only on request, and then named in the scenario's description."""
    path = andes.get_case("kundur/kundur_motor.xlsx")
    with pytest.raises(CaseError) as err:
        import_andes(path)
    msg = str(err.value)
    assert "Toggle 1 of Motor5 1 at t = 2 s" in msg and "--skip-unsupported" in msg
    raw = import_andes(path, skip_unsupported=True)
    assert "Motor5" in raw["scenarios"]["andes-events"]["description"]


def test_ieeeg1_low_pressure_share_without_second_machine_is_explained():
    """EI_33's IEEEG1_9 has K6 = 0.42 and no syn2: ANDES's own initialisation of the case fails there."""
    with pytest.raises(CaseError) as err:
        import_andes(andes.get_case("ei/EI_33.xlsx"))
    msg = str(err.value)
    assert "IEEEG1 IEEEG1_9, fields 'K2', 'K4', 'K6', 'K8'" in msg and "0.704 of the machine's power" in msg
    # with its load-shedding Toggle (no wadc event switches a load), one list of every problem of the case
    assert "Toggle 1 of PQ PQ_537" in msg and msg.count("  - ") == 3


def test_cli_skip_unsupported(tmp_path):
    from typer.testing import CliRunner

    from wadc.cli import app
    out = tmp_path / "pjm5bus.toml"
    case = andes.get_case("5bus/pjm5bus.xlsx")
    r = CliRunner().invoke(app, ["import-andes", case, "--out", str(out)])
    assert r.exit_code == 2 and "TG2" in r.output and not out.exists()
    r = CliRunner().invoke(app, ["import-andes", case, "--out", str(out), "--skip-unsupported"])
    assert r.exit_code == 0, r.output
    assert "TG2" in r.output and out.exists()


def test_skipping_a_generator_model_names_the_orphaned_static_generator():
    with pytest.raises(CaseError) as err:
        import_andes(andes.get_case("kundur/kundur_wtdta1.xlsx"), skip_unsupported=True)
    assert "PV 4" in str(err.value) and "unsupported models REGCA1" in str(err.value)


def test_cli_andes_q_split(tmp_path):
    """`--andes-q-split` reaches the importer: npcc's bus 23 has two machines whose Q split only ANDES's
    power flow fixes (10.79 / 8.83 Mvar there, equal by rating otherwise)."""
    from typer.testing import CliRunner

    from wadc.cli import app
    case = andes.get_case("npcc/npcc.xlsx")
    plain, split = tmp_path / "plain.toml", tmp_path / "split.toml"
    for out, flags in ((plain, []), (split, ["--andes-q-split"])):
        r = CliRunner().invoke(app, ["import-andes", case, "--out", str(out), *flags])
        assert r.exit_code == 0, r.output
    assert "q_split_mvar" not in plain.read_text()
    kept = [g for g in load_case(split).generator if g.q_split_mvar is not None]
    assert len(kept) >= 2 and len({round(g.q_split_mvar, 3) for g in kept}) > 1
