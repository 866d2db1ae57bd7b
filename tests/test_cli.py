"""The command line: JSON eigenvalues, simulation files, clear errors without tracebacks."""

import json

import numpy as np
import pandas as pd
from typer.testing import CliRunner

from wadc.cli import app

runner = CliRunner()


def test_eig_json_lists_modes_with_dominant_states():
    r = runner.invoke(app, ["eig", "kundur-textbook", "--variant", "manual", "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    modes = data["modes"]
    assert modes and all({"real", "imag", "frequency_hz", "damping_ratio", "dominant_states"} <= set(m) for m in modes)
    inter = min((m for m in modes if m["frequency_hz"] > 0.3), key=lambda m: m["frequency_hz"])
    assert abs(inter["frequency_hz"] - 0.545) < 0.011
    assert inter["dominant_states"][0]["state"].endswith((".omega", ".delta"))
    # inter-area mode shape: area 1 machines swing against area 2 (Kundur, Example 12.6)
    shape = {s["state"]: s for s in inter["speed_mode_shape"]}
    a1 = shape["G1.omega"]["angle_deg"]
    a3 = shape["G3.omega"]["angle_deg"]
    assert 150 < abs((a1 - a3 + 180) % 360 - 180) <= 180


def test_simulate_writes_parquet(tmp_path):
    out = tmp_path / "run.parquet"
    r = runner.invoke(app, ["simulate", "kundur-textbook", "--variant", "st1a-pss", "--scenario", "fault-bus8",
                            "--t-end", "2", "--out", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    df = pd.read_parquet(out)
    assert df["t"].iloc[-1] == 2.0 and "G3.omega" in df


def test_simulate_json_summary_names_events_unapplied_events_and_the_file(tmp_path):
    out = tmp_path / "run.csv"
    # fault-bus8: fault at 1.0 s, cleared at 1.1 s; a run to 1.05 s applies the first and not the second
    r = runner.invoke(app, ["simulate", "kundur-textbook", "--variant", "st1a-pss", "--scenario", "fault-bus8",
                            "--t-end", "1.05", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["events"] == [{"t": 1.0, "event": "fault on bus 8"}]
    assert len(data["warnings"]) == 1 and "1.1" in data["warnings"][0]
    assert data["saved"] == str(out) and data["t_end"] == 1.05
    assert data["rows"] == len(pd.read_csv(out)) and data["steps"] == 210


def test_simulate_json_of_a_run_that_stops_early_says_so_and_where_its_results_are(tmp_path):
    out = tmp_path / "run.csv"
    r = runner.invoke(app, ["simulate", "kundur-textbook", "--variant", "st1a-pss", "--scenario", "fault-bus8",
                            "--t-end", "1.5", "--max-angle", "20", "--out", str(out), "--json"])
    assert r.exit_code == 2 and "loss of synchronism at t = 1." in r.stderr
    data = json.loads(r.stdout)
    assert data["complete"] is False and data["stopped"].startswith("loss of synchronism at t = 1.")
    assert 1.0 < data["t_stopped"] < 1.5 and data["saved"] == str(out) and data["rows"] == len(pd.read_csv(out))
    ok = json.loads(runner.invoke(app, ["simulate", "kundur-textbook", "--t-end", "0.1", "--json"]).stdout)
    assert ok["complete"] is True and "stopped" not in ok


def test_simulate_adaptive_step_takes_fewer_steps_and_lands_on_the_fixed_step_run(tmp_path):
    args = ["simulate", "kundur-textbook", "--variant", "st1a-pss", "--scenario", "fault-bus8", "--t-end", "5", "--quiet"]
    fixed, adaptive = tmp_path / "fixed.parquet", tmp_path / "adaptive.parquet"
    assert runner.invoke(app, args + ["--out", str(fixed)]).exit_code == 0
    r = runner.invoke(app, args + ["--out", str(adaptive), "--max-step", "0.04"])
    assert r.exit_code == 0, r.output
    f, a = pd.read_parquet(fixed), pd.read_parquet(adaptive)
    assert len(a) < 0.8 * len(f) and a["t"].iloc[-1] == 5.0
    assert ((a["t"] >= 1.0) & (a["t"] <= 1.1)).any()          # the fault's span is stepped, not jumped
    # the adaptive run's speeds at its own step ends, against the fixed run interpolated there: the step
    # tolerance (1e-5 per step) keeps them within a few percent of the swing (Simulator docstring)
    swing = float((f["G3.omega"] - f["G1.omega"]).abs().max())
    on_grid = np.interp(a["t"], f["t"], f["G3.omega"] - f["G1.omega"])
    assert float(np.abs(on_grid - (a["G3.omega"] - a["G1.omega"])).max()) < 0.05 * swing
    for bad, why in ((["--max-step", "0.001"], "below the step"), (["--max-step", "-1"], "--max-step"),
                     (["--max-step", "0.04", "--controller", "pss"], "without --controller")):
        r = runner.invoke(app, args + bad)
        assert r.exit_code == 2 and why in r.output, r.output


def test_bad_input_is_a_message_not_a_traceback(tmp_path):
    # under CliRunner an uncaught exception is never printed: it is r.exception, with exit code 1
    bad = tmp_path / "bad.toml"
    bad.write_text('[[bus]]\nid = 1\nbase_kv = -20\n')
    r = runner.invoke(app, ["pf", str(bad)])
    assert isinstance(r.exception, SystemExit) and r.exit_code == 2
    assert "bad.toml" in r.output and "base_kv" in r.output
    r = runner.invoke(app, ["simulate", "kundur-textbook", "--scenario", "nope"])
    assert isinstance(r.exception, SystemExit) and r.exit_code == 2 and "scenario 'nope'" in r.output


def test_a_bug_is_one_line_and_debug_shows_the_traceback(monkeypatch):
    import wadc.sim.system as system

    def broken(*args, **kwargs):
        raise RuntimeError("[red]deliberate[/red] bug")
    monkeypatch.setattr(system, "solve_power_flow", broken)         # where the pf command's power flow runs
    r = runner.invoke(app, ["pf", "kundur-textbook"])
    assert isinstance(r.exception, SystemExit) and r.exit_code == 1
    assert "internal error (RuntimeError: [red]deliberate[/red] bug)" in r.output and "--debug" in r.output
    r = runner.invoke(app, ["--debug", "pf", "kundur-textbook"])
    assert isinstance(r.exception, RuntimeError)


def test_pf_json():
    r = runner.invoke(app, ["pf", "kundur-textbook", "--json"])
    assert r.exit_code == 0
    data = json.loads(r.stdout)
    assert len(data["buses"]) == 11


def test_eig_table_lists_as_many_dominant_states_as_asked(monkeypatch):
    from rich.console import Console

    import wadc.cli as cli
    monkeypatch.setattr(cli, "console", cli._Console())
    monkeypatch.setattr(cli.console, "_real", Console(width=400))     # one row a mode, however many states

    def widest(n):
        out = runner.invoke(app, ["eig", "kundur-textbook", "--variant", "manual", "--n-dominant", str(n)]).stdout
        return max(line.count(", ") + 1 for line in out.splitlines() if "omega" in line or "delta" in line)
    assert widest(1) == 1 and widest(5) == 5


def test_pf_marks_a_generator_at_its_reactive_limit_and_can_ignore_limits(tmp_path):
    from wadc.case.loader import load_case
    raw = load_case("kundur-textbook").model_dump(by_alias=True, exclude={"source", "variant"})
    raw["generator"][0]["q_max_mvar"] = 100.0   # G1 needs 185 Mvar (Kundur, Example 12.6)
    path = tmp_path / "limited.json"
    path.write_text(json.dumps(raw))
    held = json.loads(runner.invoke(app, ["pf", str(path), "--json"]).stdout)
    free = json.loads(runner.invoke(app, ["pf", str(path), "--json", "--no-q-limits"]).stdout)
    g1, g1_free = held["generators"][0], free["generators"][0]
    assert g1["id"] == "G1" and g1["at_q_limit"] and abs(g1["q_mvar"] - 100.0) < 1e-6
    assert not g1_free["at_q_limit"] and abs(g1_free["q_mvar"] - 185) < 1.5
    assert held["buses"][0]["type"] == "PQ (Q limit)" and free["buses"][0]["type"] == "PV"
    assert [b["type"] for b in held["buses"]].count("slack") == 1
    assert not any(g["at_q_limit"] for g in held["generators"][1:])
    table = runner.invoke(app, ["pf", str(path)]).stdout
    assert "at limit" in table and "-inf .. 100" in table
    assert not any(g["outside_q_range"] for g in held["generators"]) and free["generators"][0]["outside_q_range"]
    raw["generator"][2].update(q_min_mvar=-10.0, q_max_mvar=10.0)    # G3, the slack, needs 176 Mvar
    path.write_text(json.dumps(raw))
    r = runner.invoke(app, ["pf", str(path), "--json"])
    g3 = json.loads(r.stdout)["generators"][2]
    assert g3["outside_q_range"] and "the slack bus holds its voltage regardless" in r.stderr


def test_eig_never_leaves_out_an_unstable_mode(monkeypatch):
    """An aperiodic growing mode (no frequency, so not in the oscillatory table) and one above --fmax are listed
    apart, with a warning and under 'unstable_not_listed' in --json; a negative damping ratio is marked."""
    import wadc.analysis.linear as linear
    from wadc.analysis.linear import Mode
    fake = [Mode(complex(0.5, 0.0), {"G1.e1q": 1.0}), Mode(complex(0.02, 3.8), {"G3.delta": 1.0}),
            Mode(complex(-0.6, 7.1), {"G2.delta": 1.0}), Mode(complex(0.3, 40.0), {"G1.psi2d": 1.0}),
            Mode(complex(1e-8, 0.0), {"G1.delta": 1.0})]

    class Fake:
        states = ["x"] * 5

        def modes(self):
            return fake
    monkeypatch.setattr(linear, "linearize", lambda system: Fake())
    r = runner.invoke(app, ["eig", "kundur-textbook", "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert [m["real"] for m in data["modes"]] == [0.02, -0.6]
    assert sorted(m["real"] for m in data["unstable_not_listed"]) == [0.3, 0.5]      # not the rigid-body 1e-8
    r = runner.invoke(app, ["eig", "kundur-textbook"])
    text = " ".join(r.output.split())
    assert "unstable mode +0.5000+0.0000j (aperiodic): G1.e1q 1.00" in text
    assert "unstable mode +0.3000+40.0000j (6.366 Hz, above --fmax)" in text
    assert "-0.0053 unstable" in text and "0.0842 unstable" not in text


def test_long_runs_log_their_progress_when_stderr_is_not_a_terminal(monkeypatch, capsys):
    """In a log file a status line cannot redraw: a time-stamped line at each new phase (first word) and at
    most one every 15 s within a phase; counts such as '12/1540 simulations' are one phase."""
    import wadc.cli as cli
    clock = iter([0.0, 1.0, 2.0, 20.0, 21.0, 22.0, 40.0])
    monkeypatch.setattr(cli.time, "monotonic", lambda: next(clock))
    printed = []
    monkeypatch.setattr(cli.err_console, "plain", printed.append)
    lines = cli._LogLines()                                      # t0 = 0
    for msg in ("training wac: identify 1/4", "training wac: identify 2/4", "training wac: iteration 1",
                "1/10 simulations", "2/10 simulations", "3/10 simulations"):
        lines(msg)
    assert printed == ["[     1 s] training wac: identify 1/4", "[    20 s] training wac: iteration 1",
                       "[    21 s] 1/10 simulations", "[    40 s] 3/10 simulations"]
