"""wadc evaluate: the generalisation benchmark (docs/evaluate.md), its runner and its output contract."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from wadc.cli import app
from wadc.control.training import sample_disturbances
from wadc.studies import evaluate as E
from wadc.studies.runner import Runner

CONTRACT = ("controller", "scenario", "latency_s", "loss", "jitter_s", "noise", "iae_omega31", "damping_ratio",
            "damping_ratio_peaks", "damping_method", "settling_time_s", "peak_delta31_deg", "control_effort",
            "stable", "fallbacks", "latency_gain", "energy_cost")


def test_quick_end_to_end_through_the_cli(tmp_path):
    out = tmp_path / "ev"
    empty = tmp_path / "weights"
    empty.mkdir()
    res = CliRunner().invoke(app, ["evaluate", "--out", str(out), "--quick", "--serial",
                                   "--controllers", "pss,conv-wac", "--weights", str(empty)])
    assert res.exit_code == 0, res.output
    df = pd.read_parquet(out / "runs.parquet")
    assert set(CONTRACT) <= set(df.columns)
    assert pd.read_csv(out / "runs.csv").shape == df.shape
    n = len(E.suite(quick=True))
    assert sorted(df["controller"].unique()) == ["conv-wac", "pss"] and len(df) == 2 * n
    assert df["stable"].all() and np.isfinite(df["iae_omega31"]).all()
    # PSS alone does not use the PMUs: one simulation per disturbance, repeated for each condition
    pss = df[df["controller"] == "pss"]
    fault = pss[pss["scenario"] == "fault-b9-bolted-200ms"]
    assert fault["shared_run"].all() and fault["iae_omega31"].nunique() == 1 and len(fault) == 3
    conv = df[(df["controller"] == "conv-wac") & (df["scenario"] == "fault-b9-bolted-200ms")]
    assert conv["iae_omega31"].nunique() == 3            # it does see the latency and the losses
    assert (conv["stale_after_s"] > conv["latency_s"]).all()
    # the latency schedule (on by default): full gain at 50 ms; at 300 ms the residue damper is not certified,
    # so it is local control alone, exactly PSS's run, and the reason is logged
    at = conv.set_index("latency_s")
    assert at.loc[0.05, "latency_gain"].min() == 1.0 and at.loc[0.3, "latency_gain"] == 0.0
    assert at.loc[0.3, "iae_omega31"] == fault["iae_omega31"].iloc[0]
    assert "latency schedule" in at.loc[0.3, "fallback_reasons"]
    s = json.loads((out / "summary.json").read_text())
    assert "better" in s["definition"]
    assert set(s["controllers"]) == {"pss", "conv-wac"}
    for key, p in s["controllers"].items():
        assert {"runs", "better_than_pss", "better_than_best_baseline", "unstable"} <= set(p)
        assert p["runs"] == n
    # the counts agree with the table
    c = df[df["controller"] == "conv-wac"].set_index(list(E.RUN_KEY))["iae_omega31"]
    p = pss.set_index(list(E.RUN_KEY))["iae_omega31"].reindex(c.index)
    assert s["controllers"]["conv-wac"]["better_than_pss"] == int((c <= 0.99 * p).sum())
    assert (df["net_omega31"] <= df["iae_omega31"] * (1 + 1e-12)).all()      # |integral| <= integral of |.|
    assert s["suite"]["pss_one_signed"] == 0         # the quick suite's PSS-alone omega_31 all change sign
    assert s["skipped"] == {}
    assert any(n.startswith("`conv-wac` latency schedule") for n in s["notes"])
    md = (out / "summary.md").read_text()
    assert "figures/vs_latency.png" in md and "figures/vs_loss.png" in md and "Skipped" not in md
    assert (out / "figures" / "vs_latency.png").stat().st_size > 1000
    assert not list(tmp_path.glob(".ev.*"))                # no temporary folder left behind


def test_same_results_serial_and_two_workers():
    cases = [E.Case(E._BY_NAME["fault-b9-bolted-200ms"], E.Comms(0.15, 0.1, 0.02, E.NOISE), E.NOMINAL_OP, "comms"),
             E.Case(E._BY_NAME["load-L9-plus5pct"], E.Comms(0.05, 0.3), (9.0, 1.06), "operating-point")]
    from wadc.studies.paper import Study
    kw = dict(controllers=["conv-wac"], quick=True, seed=3, cases=cases, study=Study())
    with Runner(serial=True) as r:
        a = E.evaluate(runner=r, **kw)
    with Runner(n_workers=2) as r:
        assert r.workers == 2
        b = E.evaluate(runner=r, **kw)
    assert len(a.rows) == len(b.rows) == 2
    for ra, rb in zip(a.rows, b.rows):
        assert ra["fallback_frames"] > 0 or ra["loss"] == 0  # losses and noise are in play
        for k, v in ra.items():
            if k == "wall_s":
                continue
            if isinstance(v, float) and math.isnan(v):
                assert math.isnan(rb[k]), k
            else:
                assert rb[k] == v, (k, v, rb[k])


def test_suite_disjoint_from_the_training_sampler():
    suite_sigs = {d.name: E.signature(d.events(_FakeSystem())) for d in E.DISTURBANCES}
    train_sigs = set()
    for seed in range(300):
        for d in sample_disturbances(40, seed):
            train_sigs.add(E.signature(d.events()))
    clash = {n: s for n, s in suite_sigs.items() if s in train_sigs}
    assert not clash
    # the comparison does see a training-like disturbance (a fault at bus 7, a Vref pulse on G1)
    probe = [E.EvalDisturbance("p1", "fault", "7", 0.3, 0.2), E.EvalDisturbance("p2", "vref-pulse", "G1", 1.0, -0.5)]
    assert all(E.signature(p.events(None)) in train_sigs for p in probe)
    # and the suite has what the benchmark promises: both areas, the tie, every kind of disturbance
    kinds = {d.kind for d in E.DISTURBANCES}
    assert kinds == {"fault", "fault-trip", "line-trip", "trip-reclose", "vref-pulse", "vref-step", "pref-pulse",
                     "pref-step", "load-step", "wind"}
    buses = {int(d.target) for d in E.DISTURBANCES if d.kind.startswith("fault")}
    assert {2, 7} & buses and {3, 9, 13} <= buses and 8 in buses
    for ref in ("vref", "pref"):      # both signs of every reference
        assert {d.size > 0 for d in E.DISTURBANCES if d.kind.startswith(ref)} == {True, False}
    full = E.suite()
    assert {c.comms.latency for c in full} == set(E.LATENCIES) and {c.comms.loss for c in full} == set(E.LOSSES)
    assert all(E.stale_limit(c) > c.latency for c in E.COMMS)


class _FakeSystem:
    """Enough of a system for the events of a load step (its P0)."""

    class _Inst:
        row = 0

        class model:
            table = "ZIPLOAD"

            @staticmethod
            def col(name):
                return 0
    by_name = {"L7": _Inst, "L9": _Inst, "L13": _Inst}
    tables = {"ZIPLOAD": (np.ones((1, 1)), None)}


def test_an_unstable_run_is_recorded_as_unstable():
    d = E.EvalDisturbance("fault-b9-bolted-600ms", "fault", "9", 0.6, 1e-4)
    task = E.Task("pss", d, E.NOMINAL_COMMS, E.NOMINAL_OP, "test", 0, 4.0)
    row = E.run_task(task, E.Context(token="test-unstable"))
    assert row["stable"] is False and "loss of synchronism" in row["instability"]
    ok = E.run_task(E.Task("pss", E.EvalDisturbance("f", "fault", "9", 0.1, 1e-4), E.NOMINAL_COMMS, E.NOMINAL_OP,
                           "test", 0, 4.0), E.Context(token="test-unstable"))
    assert ok["stable"] is True and ok["instability"] == ""
    assert math.isnan(row["energy_cost"]) and ok["energy_cost"] > 0


def test_energy_cost_is_the_critics_objective_on_the_run():
    """Column energy_cost: training's held-out yardstick (episode_cost with ACDConfig's defaults) on the suite's
    run. PSS alone lowers it against no local damping; a wide-area damper's signals are charged in it."""
    from wadc.control.loop import Supervisor
    from wadc.control.training import episode_cost
    from wadc.measurements.pmu import PMUConfig
    from wadc.studies.paper import Study
    d = E.EvalDisturbance("f", "fault", "9", 0.1, 1e-4)
    ctx = E.Context(token="test-energy-cost")
    rows = {k: E.run_task(E.Task(k, d, E.NOMINAL_COMMS, E.NOMINAL_OP, "test", 0, 6.0), ctx)
            for k in ("none", "pss", "conv-wac")}
    assert rows["pss"]["energy_cost"] < 0.97 * rows["none"]["energy_cost"]      # 58.4 against 60.7
    study = Study()
    sup = Supervisor(stale_after=E.stale_limit(E.NOMINAL_COMMS))
    run = study.run("f", "conv-wac", t_end=6.0, pmu=PMUConfig(rate=E.RATE, latency=E.NOMINAL_COMMS.latency,
                    jitter=E.NOMINAL_COMMS.jitter, loss=E.NOMINAL_COMMS.loss, noise=E.NOMINAL_COMMS.noise, seed=0),
                    supervisor=sup, events=d.events(study.system_for("conv-wac", None)), disturbance_end=d.end)
    yard = E.energy_yardstick(run.results.system.case)
    assert rows["conv-wac"]["energy_cost"] == pytest.approx(episode_cost(run.results, run.log, yard), rel=1e-9)
    run.log.u_applied[...] = 0.0                     # the same run without its signals' charge
    assert episode_cost(run.results, run.log, yard) < rows["conv-wac"]["energy_cost"]


def test_headline_counts_on_known_rows():
    # on b wac's energy cost is lower than conv-wac's (the best IAE), PSS alone's lower still: counted apart
    energy = {("wac", "b"): 4.0, ("pss", "b"): 3.0}

    def row(ctrl, scen, iae, stable=True):
        return {"controller": ctrl, "scenario": scen, "wind_ms": 12.0, "load_scale": 1.0, "latency_s": 0.05,
                "loss": 0.0, "jitter_s": 0.0, "noise": 0.0, "iae_omega31": iae, "stable": stable, "fallbacks": 0,
                "energy_cost": energy.get((ctrl, scen), 10.0 * iae),
                "damping_ratio": 0.1, "group": "nominal", "t_end_s": 10.0, "shared_run": False,
                "net_omega31": {"a": 0.995, "c": 1.0}.get(scen, 0.3) * iae}   # PSS alone one-signed on a (c unstable)
    rows = [row("pss", "a", 1.0), row("conv-wac", "a", 0.8), row("wac", "a", 0.7),
            row("pss", "b", 1.0), row("conv-wac", "b", 0.5), row("wac", "b", 0.6),
            row("pss", "c", 1.0, stable=False), row("conv-wac", "c", 2.0), row("wac", "c", 0.995, stable=False),
            row("pss", "d", 1.0), row("conv-wac", "d", 1.0), row("wac", "d", 0.995)]   # 0.5 % is not better
    summary = E.summarise(E.Evaluation(rows, {}, ["pss", "conv-wac", "wac"], 1.0, 1, 40.0))
    assert summary["suite"]["pss_one_signed"] == 1 and summary["suite"]["pss_one_signed_scenarios"] == ["a"]
    assert "1 run(s) (a) PSS alone's omega_31 never changes sign" in E._markdown(summary, [])
    # on a both beat PSS alone (synthetic rows: their IAE is not held to the net change)
    assert "Better than PSS alone by the margin in them: `conv-wac` 1, `wac` 1." in E._markdown(summary, [])
    s = summary["controllers"]
    assert (s["wac"]["better_than_pss_one_signed"], s["pss"]["better_than_pss_one_signed"]) == (1, None)
    tied = E.summarise(E.Evaluation([dict(r, iae_omega31=1.0) if r["scenario"] == "a" else r for r in rows], {},
                                    ["pss", "conv-wac", "wac"], 1.0, 1, 40.0))
    assert "No controller is better than PSS alone by the margin in any of them." in E._markdown(tied, [])
    assert s["wac"]["better_than_pss"] == 2 and s["wac"]["better_than_best_baseline"] == 1
    assert s["wac"]["unstable"] == 1
    assert s["conv-wac"]["better_than_pss"] == 3 and s["conv-wac"]["better_than_best_baseline"] == 3
    assert s["pss"]["better_than_pss"] is None and s["pss"]["better_than_best_baseline"] == 0
    # on the energy cost: wac lower than the best other baseline (by energy cost) on a only; its ratio to PSS
    # 0.7 / 1.333 / 0.995
    assert s["wac"]["lower_energy_cost_than_best_baseline"] == 1 and s["conv-wac"]["lower_energy_cost_than_best_baseline"] == 2
    assert math.isclose(s["wac"]["median_energy_cost_ratio_to_pss"], 0.995)
    # geometric means over the three runs where both are stable (PSS alone is unstable on c, so is wac)
    gm_pss, gm_best = (0.7 * 0.6 * 0.995) ** (1 / 3), (0.7 / 0.8 * 0.6 / 0.5 * 0.995) ** (1 / 3)
    assert s["wac"]["geomean_iae_ratio_to_pss"] == pytest.approx(gm_pss, rel=1e-12)
    assert s["wac"]["geomean_iae_ratio_to_best_baseline"] == pytest.approx(gm_best, rel=1e-12)
    assert (f"| wac | 4 | 2/4 | 1/4 | 1 | 0 | 0.700 | {gm_pss:.3f} (3) | {gm_best:.3f} (3) | 0.100 | 0.995 | 1/4 |"
            in E._markdown(summary, []))
    # by disturbance: a second run of b (another latency) that wac wins; d is a tie within the margin
    rows.append(dict(row("pss", "b", 1.0), latency_s=0.15))
    rows.append(dict(row("conv-wac", "b", 0.5), latency_s=0.15))
    rows.append(dict(row("wac", "b", 0.25), latency_s=0.15))
    summary = E.summarise(E.Evaluation(rows, {}, ["pss", "conv-wac", "wac"], 1.0, 1, 40.0))
    by = {d["scenario"]: d for d in summary["by_disturbance"]}
    assert [d["scenario"] for d in summary["by_disturbance"]][0] == "b"          # most runs first
    assert (by["b"]["runs"], by["b"]["better_than_best_baseline"]) == (2, 1)
    assert math.isclose(by["b"]["median_iae_ratio_to_best"], (1.2 + 0.5) / 2)
    assert by["a"]["best_baseline"] == "conv-wac" and by["a"]["better_than_best_baseline"] == 1
    assert by["c"]["better_than_best_baseline"] == 0 and by["c"]["median_iae_ratio_to_best"] is None   # wac unstable
    assert by["d"]["better_than_best_baseline"] == 0 and math.isclose(by["d"]["median_iae_ratio_to_best"], 0.995)
    assert sum(d["better_than_best_baseline"] for d in by.values()) == summary["controllers"]["wac"][
        "better_than_best_baseline"]
    text = E._markdown(summary, [])
    assert "| b | 2 | 1/2 | 0.850 | conv-wac |" in text
    assert "better than best other baseline" in text and "`wac` against the best other baseline" in text
    no_wac = E.summarise(E.Evaluation([r for r in rows if r["controller"] != "wac"], {}, ["pss", "conv-wac"], 1.0,
                                      1, 40.0))
    assert no_wac["by_disturbance"] == [] and "by disturbance" not in E._markdown(no_wac, [])
    # the proposed controller's settings chosen with the suite in view are said beside its counts
    assert E.SELECTED_ON_SUITE in text and E.SELECTED_ON_SUITE not in E._markdown(no_wac, [])


def test_reproduce_report_links_the_evaluation(tmp_path):
    from wadc.studies.reproduce import _evaluation_link
    assert _evaluation_link(tmp_path / "reproduce", tmp_path / "evaluate") == ""
    ev = E.Evaluation([{"controller": "pss", "scenario": "a", "wind_ms": 12.0, "load_scale": 1.0, "latency_s": 0.05,
                        "loss": 0.0, "jitter_s": 0.0, "noise": 0.0, "iae_omega31": 1.0, "stable": True,
                        "fallbacks": 0, "damping_ratio": 0.1, "group": "nominal", "t_end_s": 10.0,
                        "shared_run": True}], {}, ["pss"], 1.0, 1, 10.0)
    (tmp_path / "evaluate").mkdir()
    (tmp_path / "evaluate" / "summary.json").write_text(json.dumps(E.summarise(ev)))
    text = _evaluation_link(tmp_path / "reproduce", tmp_path / "evaluate")
    assert "](../evaluate/summary.md)" in text and "`pss`: n/a / n/a of 1, geomean n/a, 0 unstable" in text


@pytest.mark.parametrize("args, message", [
    (["--controllers", "pss,conv-wca"], "unknown controller 'conv-wca'"),
    (["--controllers", "wac", "--weights", "{empty}"], "has no wac.npz (for 'wac')"),
    (["--controllers", "pss,wac,wac-frozen,sb3", "--weights", "{empty}"],
     "has no wac.npz (for 'wac'), wac.npz (for 'wac-frozen'), sb3.npz (for 'sb3')"),
    (["--serial", "--workers", "2"], "--serial"),
    (["--workers", "0"], "--workers must be >= 1"),
    (["--weights", "{missing}"], "not a folder"),
    (["--out", "{other}"], "not a folder wadc wrote"),
    (["--out", "{other}", "--force"], "not a folder wadc wrote"),
    (["--out", "{earlier}"], "already holds results; pass --force"),
    (["--seed", "-1"], "--seed must be an integer"),
    (["--controllers", "wac", "--weights", "{swapped}"], "needs 'wac' weights"),
    (["--controllers", "pss,wac-init", "--weights", "{empty}"], "has no wac-init.npz"),
])
def test_bad_options_are_clear_errors(tmp_path, args, message):
    from wadc.control.acd import AdaptiveCriticWAC
    from wadc.studies.paper import acd_config
    (tmp_path / "swapped").mkdir()          # the generator-only controller's weights under the name wac.npz
    AdaptiveCriticWAC(acd_config("wac-no-wind")[0]).save(tmp_path / "swapped" / "wac.npz", label="wac-no-wind")
    (tmp_path / "empty").mkdir()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "precious.txt").write_text("keep me")
    (tmp_path / "earlier").mkdir()          # an earlier result (its manifest)
    (tmp_path / "earlier" / "manifest.json").write_text(json.dumps({"command": "evaluate", "files": {},
                                                                   "versions": {"wadc": "0"}}))
    args = [a.format(empty=tmp_path / "empty", missing=tmp_path / "missing", other=tmp_path / "other",
                     swapped=tmp_path / "swapped", earlier=tmp_path / "earlier") for a in args]
    res = CliRunner().invoke(app, ["evaluate", "--out", str(tmp_path / "ev"), "--quick", *args])
    assert res.exit_code == 2 and message in " ".join(res.output.split()), res.output
    assert not (tmp_path / "ev").exists() and (tmp_path / "other" / "precious.txt").exists()


def test_a_governor_step_leaves_omega31_one_signed_with_a_damped_swing_on_it():
    """A governor reference step moves omega_31 one way: under PSS alone it never changes sign, so its IAE is
    the net angle change (the diagnostic flags it), yet a damped inter-area swing rides on the drift (the
    damping estimate finds the 0.6 Hz mode at zeta about 0.13): one-signed is not "no swing", the IAE just
    cannot see the swing's damping there. A fault's omega_31 swings through zero."""
    from wadc.studies.paper import Study
    study = Study()
    rows = {}
    for name in ("pref-step-G1-plus0.05", "fault-b9-bolted-200ms"):
        d = E._BY_NAME[name]
        m = study.run(name, "pss", t_end=6.0, events=d.events(study.system), disturbance_end=d.end).metrics
        rows[name] = {"stable": True, **m}
    step, fault = rows["pref-step-G1-plus0.05"], rows["fault-b9-bolted-200ms"]
    assert step["net_omega31"] == pytest.approx(step["iae_omega31"], rel=1e-3) and E._one_signed(step)
    assert 0.5 < step["frequency_hz"] < 0.8 and 0.08 < step["damping_ratio"] < 0.2
    assert fault["net_omega31"] < 0.5 * fault["iae_omega31"] and not E._one_signed(fault)
    assert not E._one_signed({**step, "stable": False})


def test_the_teacher_row_is_the_loaded_critics_initialisation(tmp_path):
    """`teacher` runs the law the loaded weights were warm-started on (their `teacher_areas`; weights saved
    before that field existed imitated the own-speed law), not whatever the default is now."""
    from wadc.control.acd import ACDConfig, AdaptiveCriticWAC
    from wadc.io.weights import load_weights, save_weights
    from wadc.studies.paper import Study
    study = Study()
    assert study.controller("teacher").areas is ACDConfig().teacher_areas
    own = AdaptiveCriticWAC(ACDConfig(teacher_areas=False, seed=1))
    path = AdaptiveCriticWAC(ACDConfig(teacher_areas=True, seed=1)).save(tmp_path / "areas.npz")
    for ctrl, areas in ((own, False), (AdaptiveCriticWAC.load(path), True)):
        study.weights = {"wac": ctrl}
        assert study.controller("teacher").areas is areas
    w = load_weights(path)
    del w.config["teacher_areas"]
    save_weights(tmp_path / "old.npz", w)
    study.weights = {"wac-dhp": AdaptiveCriticWAC.load(tmp_path / "old.npz")}
    assert study.controller("teacher").areas is False
    assert study.controller("teacher").local_age == 0.0
    study.weights = {"wac": AdaptiveCriticWAC(ACDConfig(teacher_local_age=0.075, seed=1))}
    assert study.controller("teacher").local_age == 0.075
    assert (study.controller("teacher").K_G, study.controller("teacher").K_P) == (20.0, 20.0)
    # the gains travel with the weights; files saved before the fields existed imitated the law with gains of 10
    w = load_weights(AdaptiveCriticWAC(ACDConfig(teacher_K_G=15.0, teacher_K_P=5.0, seed=1)).save(tmp_path / "t.npz"))
    save_weights(tmp_path / "t.npz", w)
    study.weights = {"wac": AdaptiveCriticWAC.load(tmp_path / "t.npz")}
    assert (study.controller("teacher").K_G, study.controller("teacher").K_P) == (15.0, 5.0)
    del w.config["teacher_K_G"], w.config["teacher_K_P"]
    save_weights(tmp_path / "t-old.npz", w)
    study.weights = {"wac": AdaptiveCriticWAC.load(tmp_path / "t-old.npz")}
    assert (study.controller("teacher").K_G, study.controller("teacher").K_P) == (10.0, 10.0)
    study.weights = {"wac": AdaptiveCriticWAC.load(AdaptiveCriticWAC(ACDConfig(teacher_K_G=15.0, teacher_K_P=5.0,
                                                                               seed=1)).save(tmp_path / "g.npz"))}
    assert (study.controller("teacher").K_G, study.controller("teacher").K_P) == (15.0, 5.0)
    study.weights = {}
    assert (study.controller("teacher").K_G, study.controller("teacher").K_P) == (20.0, 20.0)
    with pytest.raises(ValueError, match="teacher gains must be >= 0"):
        ACDConfig(teacher_K_G=-10.0).validate()


def test_wac_init_loads_from_the_weights_folder_and_older_folders_still_evaluate(tmp_path):
    """`wac-init` (the initial weights of `wac`) comes from DIR/wac-init.npz; a folder written before it existed
    still gives every other key, with a note for `wac-init`."""
    from wadc.control.acd import AdaptiveCriticWAC
    from wadc.case.loader import load_case
    from wadc.io.weights import case_fingerprint
    from wadc.studies.paper import STUDY_CASE, Study, acd_config
    fp = case_fingerprint(load_case(STUDY_CASE))
    for key in ("wac", "wac-init"):
        AdaptiveCriticWAC(acd_config("wac")[0]).save(tmp_path / f"{key}.npz", label=key, meta={"run_id": "r"},
                                                      fingerprint=fp)
    study = Study()
    notes, _ = E.prepare_controllers(study, ["wac", "wac-init"], tmp_path, 0, True, tmp_path / "scratch", print)
    assert set(study.weights) == {"wac", "wac-init"} and study.controller("wac-init").learning is True
    (tmp_path / "wac-init.npz").unlink()
    study = Study()
    notes, _ = E.prepare_controllers(study, ["wac", "wac-init"], tmp_path, 0, True, tmp_path / "scratch", print)
    assert set(study.weights) == {"wac"} and any("no " in n and "wac-init.npz" in n for n in notes), notes
    ok, skipped, _ = E.controller_notes(study, ["wac", "wac-init"])
    assert ok == ["wac"] and "wac-init.npz" in skipped["wac-init"]


def test_a_growing_oscillation_is_unstable_even_when_the_machines_stay_in_step():
    """A swing that grows is unstable although no machine has slipped a pole in the window (the first
    version's lesson: a yardstick that calls a growing oscillation fine). Known answers first, through the
    real estimators: omega = A e^(-zeta w t) sin(w t) at 0.6 Hz with zeta = -0.01 is flagged, +0.01 and a
    trace with no swing are not. Then the suite itself: Kundur's system without PSS after a 100 ms bolted
    fault at bus 9 swings at 0.6 Hz with negative damping (the paper's no-control case, zeta about -0.009 on
    the suite's 10 s), while PSS alone damps it."""
    from wadc.analysis.damping import estimate_damping
    t = np.arange(0.0, 10.0, 1 / 60)
    w = 2 * math.pi * 0.6

    def row(y):
        est = estimate_damping(t, y, t_start=0.5)
        return {"damping_ratio": est.zeta, "damping_ratio_peaks": est.zeta_peaks, "damping_agree": est.agree,
                "damping_method": est.method, "frequency_hz": est.frequency_hz}
    for zeta, growing in ((-0.01, True), (0.01, False), (-0.002, True)):
        r = row(1e-3 * np.exp(-zeta * w * t) * np.sin(w * t))
        assert bool(E.growing_oscillation(r)) is growing, (zeta, r)
    assert E.growing_oscillation(row(1e-3 * (1 - np.exp(-t)))) == ""
    # parquet gives numpy bools; None (no verdict) and disagreement claim nothing
    assert E.growing_oscillation({"damping_ratio": -0.01, "damping_ratio_peaks": -0.011, "damping_agree": np.True_})
    for agree in (None, False, math.nan):
        assert E.growing_oscillation({"damping_ratio": -0.01, "damping_ratio_peaks": -0.011,
                                      "damping_agree": agree}) == ""
    assert E.growing_oscillation({"damping_ratio": -0.001, "damping_ratio_peaks": 0.001, "damping_agree": True}) == ""

    d = E.EvalDisturbance("fault-b9-bolted-100ms", "fault", "9", 0.1, 1e-4)
    ctx = E.Context(token="test-growing")
    none, pss = (E.run_task(E.Task(k, d, E.NOMINAL_COMMS, E.NOMINAL_OP, "test", 0, 10.0), ctx) for k in ("none", "pss"))
    assert none["stable"] is False and none["instability"].startswith("growing oscillation"), none["instability"]
    assert -0.02 < none["damping_ratio"] < 0
    assert pss["stable"] is True and pss["damping_ratio"] > 0.05


def test_two_evaluations_compare_run_by_run(tmp_path, capsys):
    """benchmarks/compare_evaluations.py on two small folders with known differences: one controller's IAE
    moved in one of its two runs (by -20 %), the other's did not; the proposed controller's counts against it."""
    import importlib.util
    import re
    from pathlib import Path
    spec = importlib.util.spec_from_file_location(
        "compare_evaluations", Path(__file__).parents[1] / "benchmarks" / "compare_evaluations.py")
    cmp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cmp)

    def folder(name, lqr_b):
        rows = []
        for key, a, b in (("lqr", 1.0, lqr_b), ("wac", 0.9, 0.9)):
            for scen, iae, lat in (("a", a, 0.05), ("b", b, 0.15)):
                rows.append({"controller": key, "scenario": scen, "wind_ms": 12.0, "load_scale": 1.0,
                             "latency_s": lat, "loss": 0.0, "jitter_s": 0.0, "noise": 0.0, "iae_omega31": iae,
                             "stable": True, "latency_gain": 1.0})
        (tmp_path / name).mkdir()
        pd.DataFrame(rows).to_parquet(tmp_path / name / "runs.parquet")
        return tmp_path / name
    old, new = folder("old", 1.0), folder("new", 0.8)
    assert cmp.main([str(old), str(new), "--controller", "lqr"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"lqr\s+2\s+1\s+0\.9000", out) and re.search(r"wac\s+2\s+2\s+1\.0000", out), out
    assert "old: better 2, worse 0 of 2" in out and "new: better 1, worse 1 of 2" in out, out


def test_geometric_mean_orders_what_the_counts_cannot():
    # three controllers whose run-by-run wins form a cycle (A beats B in 2 of 3 runs, B beats C, C beats A), while
    # the geometric mean of their IAE over PSS alone's is a consistent order: known answers by hand
    iae = {"r1": {"A": 1.0, "B": 1.1, "C": 1.2}, "r2": {"A": 5.0, "B": 1.0, "C": 1.1},
           "r3": {"A": 1.1, "B": 1.3, "C": 1.0}}

    def row(ctrl, scen, value, stable=True):
        return {"controller": ctrl, "scenario": scen, "wind_ms": 12.0, "load_scale": 1.0, "latency_s": 0.05,
                "loss": 0.0, "jitter_s": 0.0, "noise": 0.0, "iae_omega31": value, "stable": stable, "fallbacks": 0,
                "energy_cost": value, "damping_ratio": 0.1, "group": "nominal", "t_end_s": 10.0,
                "shared_run": False, "net_omega31": 0.3 * value}
    rows = [row("pss", s, 2.0) for s in iae] + [row(c, s, v) for s, by in iae.items() for c, v in by.items()]
    by_run = {s: {r["controller"]: r for r in rows if r["scenario"] == s} for s in iae}
    wins = {(a, b): sum(E._better(by_run[s][a], by_run[s][b]) for s in iae) for a in "ABC" for b in "ABC" if a != b}
    assert wins[("A", "B")] == wins[("B", "C")] == wins[("C", "A")] == 2          # a cycle of "most runs"
    summary = E.summarise(E.Evaluation(rows, {}, ["pss", "A", "B", "C"], 1.0, 1, 40.0))
    s = summary["controllers"]
    gm = {c: math.prod(iae[r][c] / 2.0 for r in iae) ** (1 / 3) for c in "ABC"}
    for c in "ABC":
        assert s[c]["geomean_iae_ratio_to_pss"] == pytest.approx(gm[c], rel=1e-12)
        assert s[c]["geomean_runs_pss"] == 3
    assert s["A"]["geomean_iae_ratio_to_pss"] > s["B"]["geomean_iae_ratio_to_pss"] > s["C"]["geomean_iae_ratio_to_pss"]
    # A / C over the runs = (A / B) (B / C): the ratio of the scores is the geometric mean of the run ratios
    ac = math.prod(iae[r]["A"] / iae[r]["C"] for r in iae) ** (1 / 3)
    assert s["A"]["geomean_iae_ratio_to_pss"] / s["C"]["geomean_iae_ratio_to_pss"] == pytest.approx(ac, rel=1e-12)
    # no baseline but PSS alone here: its IAE 2.0 is every run's best other baseline
    assert s["B"]["geomean_iae_ratio_to_best_baseline"] == pytest.approx(gm["B"], rel=1e-12)
    assert s["pss"]["geomean_iae_ratio_to_pss"] is None
    text = E._markdown(summary, [])
    assert f"| A | 3 | 2/3 | 2/3 | 0 | 0 | 0.550 | {gm['A']:.3f} | {gm['A']:.3f} |" in text
    # an unstable run leaves the mean, and the cell says over how many runs it is
    rows[-1] = row("C", "r3", 1.0, stable=False)
    s = E.summarise(E.Evaluation(rows, {}, ["pss", "A", "B", "C"], 1.0, 1, 40.0))["controllers"]
    assert s["C"]["geomean_runs_pss"] == 2
    assert s["C"]["geomean_iae_ratio_to_pss"] == pytest.approx((0.6 * 0.55) ** 0.5, rel=1e-12)
    assert E._geomean_cell(s["C"]["geomean_iae_ratio_to_pss"], 2, 3) == f"{(0.6 * 0.55) ** 0.5:.3f} (2)"
