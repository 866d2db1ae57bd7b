"""End to end: a short `wadc reproduce` (reduced training) writes every figure, the metrics with all keys,
the time series and the report (issue 4)."""

import json

import pandas as pd
from typer.testing import CliRunner

from wadc.cli import app
from wadc.studies.paper import CASES, METRIC_KEYS, Study


def test_reproduce_quick_writes_everything(tmp_path):
    out = tmp_path / "repro"
    r = CliRunner().invoke(app, ["reproduce", "--out", str(out), "--quick"])
    assert r.exit_code == 0, r.output
    for fig in ("fig6_case1.png", "fig7_wind.png", "fig8_case2.png", "fig9_control.png"):
        assert (out / "figures" / fig).stat().st_size > 10_000
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {"case1-vref", "case2-fault"}
    assert set(metrics["case1-vref"]) == {"pss", "wac-no-wind", "wac"}
    assert set(metrics["case2-fault"]) == {"none", "pss", "conv-wac", "wac"}
    for case, per in metrics.items():
        for key, m in per.items():
            assert set(METRIC_KEYS) <= set(m)
    # issue 7: the PMU estimate of the energy function against the actual one after clearing
    assert set(metrics["case2-fault"]["wac"]["energy_estimate"]) == {"corr", "rms_frac"}
    # the paper's qualitative ranking for the fault: no control is the worst damped
    c2 = metrics["case2-fault"]
    assert c2["none"]["damping_ratio"] < c2["pss"]["damping_ratio"]
    assert c2["none"]["iae_omega31"] > c2["pss"]["iae_omega31"]
    report = (out / "report.md").read_text()
    assert "figures/fig8_case2.png" in report and "| case2-fault |" in report and "residue" in report
    for case, keys in CASES.items():
        for key in keys:
            df = pd.read_parquet(out / "timeseries" / f"{case}__{key}.parquet")
            assert df["t"].iloc[-1] == 10.0
    assert (out / "weights" / "wac.npz").exists() and (out / "weights" / "wac-no-wind.npz").exists()

    # reuse the weights: same metrics for the deterministic controllers, no training
    out2 = tmp_path / "again"
    r = CliRunner().invoke(app, ["reproduce", "--out", str(out2), "--weights", str(out / "weights")])
    assert r.exit_code == 0, r.output
    m2 = json.loads((out2 / "metrics.json").read_text())
    assert m2["case2-fault"]["wac"] == metrics["case2-fault"]["wac"]
    assert not (out2 / "weights").exists()
    # every image either report links exists inside its folder; the second names where its weights came from
    import re
    for folder in (out, out2):
        links = re.findall(r"!\[[^]]*\]\(([^)]+)\)", (folder / "report.md").read_text())
        assert any("training_curves" in link for link in links)
        assert all((folder / link).is_file() for link in links), links
    again = (out2 / "report.md").read_text()
    assert f"Weights loaded from {out / 'weights'} (budget quick, seed 0, run_id " in again
    assert "Weights trained in this run" in report


def test_simulate_with_a_controller(tmp_path):
    out = tmp_path / "conv.parquet"
    r = CliRunner().invoke(app, ["simulate", "kundur-wind", "--scenario", "case2-fault", "--controller", "conv-wac",
                                 "--t-end", "3", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert pd.read_parquet(out)["t"].iloc[-1] == 3.0
    r = CliRunner().invoke(app, ["simulate", "kundur-wind", "--scenario", "case2-fault", "--controller", "conv-wac",
                                 "--t-end", "3", "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    expected = Study().run("case2-fault", "conv-wac", t_end=3.0).metrics
    assert data["metrics"]["iae_omega31"] == expected["iae_omega31"] > 0
    assert data["metrics"]["peak_delta31_deg"] == expected["peak_delta31_deg"]
    assert [e["event"] for e in data["events"]] == ["fault on bus 13", "fault cleared at bus 13"]
    assert data["saved"] is None and isinstance(data["supervisor"], list) and data["warnings"] == []
    # the gust's wind series runs to 18 s: without --t-end the run takes the scenario's 30 s, not the study's 10
    r = CliRunner().invoke(app, ["simulate", "kundur-wind", "--scenario", "wind-gust", "--controller", "pss", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["t_end"] == 30.0
    r = CliRunner().invoke(app, ["simulate", "kundur-wind", "--scenario", "case2-fault", "--controller", "wac"])
    assert r.exit_code == 2 and "--weights" in r.output
