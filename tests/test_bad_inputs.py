"""Bad and edge inputs, table-driven (issue 9): each row is an input, the expected exit code (or exception)
and a fragment of the message. Every row was a traceback, a misleading error or a silent wrong result
before the reliability work; none may come back. Runs use short horizons (at most 1 s of simulated time)."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest
from typer.testing import CliRunner

from wadc.case.loader import case_from_dict, load_case
from wadc.cli import app
from wadc.control.acd import AdaptiveCriticWAC
from wadc.errors import CaseError, LossOfSynchronism, OutputError, SimulationDiverged, WeightsError
from wadc.io.output import OutputFolder
from wadc.io.weights import Weights, case_fingerprint, load_weights, save_weights
from wadc.sim.events import BranchTrip, BusFault, ParameterChange
from wadc.sim.simulator import Simulator
from wadc.sim.system import build_system
from wadc.studies.paper import STUDY_CASE, acd_config

runner = CliRunner()


def _save_pair(folder, run_ids=("r1", "r1"), swap=False):
    """A weights folder as `wadc train` writes it (untrained networks: identity is what is tested)."""
    folder.mkdir()
    fp = case_fingerprint(load_case(STUDY_CASE))
    for (key, rid), name in zip(zip(("wac", "wac-no-wind"), run_ids),
                                ("wac-no-wind", "wac") if swap else ("wac", "wac-no-wind")):
        AdaptiveCriticWAC(acd_config(key)[0]).save(folder / f"{name}.npz", meta={"run_id": rid}, label=key,
                                                fingerprint=fp)
    rep = {"cost_untrained": 1.0, "cost_trained": 1.0, "cost_teacher": 1.0, "identifier_rmse_heldout": 0.1,
           "persistence_rmse_heldout": 0.1, "episodes": 0, "kept_after_episode": 0, "validation": [],
           "wall_s": 0.0}
    (folder / "training.json").write_text(json.dumps({k: {**rep, "run_id": r}
                                                      for k, r in zip(("wac", "wac-no-wind"), run_ids)}))
    return folder


def _as_wadcs(folder):
    """Mark ``folder`` as a result folder wadc wrote: a manifest of its command, wadc's version and every file
    in it (what `--force` may replace)."""
    files = {str(f.relative_to(folder)): "0" * 64 for f in folder.rglob("*") if f.is_file()}
    (folder / "manifest.json").write_text(json.dumps({"command": "train", "versions": {"wadc": "0"},
                                                      "files": files}))


def _rewrite(src, dst, edit_header=None, edit_arrays=None):
    """Copy a weights file, editing its header or arrays without fixing the checksum."""
    with np.load(src, allow_pickle=False) as d:
        arrays = {k: d[k] for k in d.files}
    header = json.loads(arrays.pop("__header__").tobytes().decode())
    if edit_header:
        edit_header(header)
    if edit_arrays:
        edit_arrays(arrays)
    np.savez(dst, __header__=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8), **arrays)
    return dst


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    f = {"dir": d}
    f["good"] = _save_pair(d / "good")
    f["swapped"] = _save_pair(d / "swapped", swap=True)
    f["mixed"] = _save_pair(d / "mixed", run_ids=("r1", "r2"))
    (d / "holder").mkdir()                # a result folder of wadc's with weights inside it
    f["held"] = _save_pair(d / "holder" / "weights")
    _as_wadcs(d / "holder")
    wac = f["good"] / "wac.npz"
    data = wac.read_bytes()
    (d / "truncated.npz").write_bytes(data[: len(data) // 2])
    (d / "empty.npz").write_bytes(b"")
    (d / "text.npz").write_text("hello, not weights")       # numpy would call it pickled data, loadable unsafely
    (d / "pk.npz").write_bytes(b"PK" + bytes(range(200)))    # a zip's two letters, then noise
    import zipfile
    with zipfile.ZipFile(d / "member.npz", "w") as z:        # numpy hands back a member that is not .npy as bytes
        z.writestr("__header__.npy", b"garbage")
    with zipfile.ZipFile(d / "member-sb3.npz", "w") as z:
        z.writestr("config_json.npy", b"garbage")
    np.savez(d / "object.npz", **{"__header__": np.frombuffer(b"{}", dtype=np.uint8)},
             x=np.array([{"a": 1}], dtype=object))
    _rewrite(wac, d / "int.npz", edit_arrays=lambda a: a.__setitem__("action.W1", a["action.W1"].astype(np.int64)))

    def tamper(a):
        a["critic.W2"] = a["critic.W2"].copy()
        a["critic.W2"][0, 0] += 1e-3
    _rewrite(wac, d / "tampered.npz", edit_arrays=tamper)
    _rewrite(wac, d / "version.npz", edit_header=lambda h: h.__setitem__("version", 99))
    w = load_weights(wac)
    save_weights(d / "gamma.npz", Weights("acd", w.arrays, {**w.config, "gamma": 5.0}, w.channels, "wac",
                                          w.fingerprint, w.meta))
    save_weights(d / "hidden.npz", Weights("acd", w.arrays, {**w.config, "hidden": ["a", 25, 25]}, w.channels,
                                           "wac", w.fingerprint, w.meta))
    save_weights(d / "lqr.npz", Weights("lqr", {"K": np.zeros((6, 6))}, {}, w.channels, "lqr"))
    save_weights(d / "othersys.npz", Weights("acd", w.arrays, w.config, w.channels, "wac", "0" * 64, w.meta))
    np.savez(d / "old.npz", config_json=np.array(json.dumps(w.config)), **w.arrays)
    np.save(d / "single.npy", np.zeros(3))
    os.replace(d / "single.npy", d / "single.npz")

    raw = load_case("kundur-textbook").model_dump(by_alias=True, exclude={"source", "variant"})
    dup = json.loads(json.dumps(raw))
    dup["line"][3]["id"] = dup["line"][2]["id"]
    (d / "dup_branch.json").write_text(json.dumps(dup))
    for name, value in (("h0", 0.0), ("hneg", -2.0)):
        c = json.loads(json.dumps(raw))
        c["scenarios"] = {"bad": {"t_end": 1.0, "events": [
            {"type": "parameter_change", "device": "G1", "param": "H", "value": value, "t": 0.2}]}}
        (d / f"{name}.json").write_text(json.dumps(c))
    late = json.loads(json.dumps(raw))
    late["scenarios"] = {"late": {"t_end": 1.0, "events": [{"type": "bus_fault", "bus": 8, "t_on": 2.0}]}}
    (d / "late.json").write_text(json.dumps(late))
    (d / "existing.parquet").write_bytes(b"old result")
    (d / "blocker").write_text("a file where a folder is expected")
    (d / "binary.toml").write_bytes(b"\xff\xfe\x00bus")
    (d / "folder.csv").mkdir()
    (d / "full").mkdir()                  # an earlier result of wadc's (its manifest)
    (d / "full" / "old.txt").write_text("old result")
    _as_wadcs(d / "full")
    (d / "foreign").mkdir()               # the user's own folder
    (d / "foreign" / "notes.txt").write_text("the user's")
    (d / "foreign-manifest").mkdir()      # the user's own folder with a manifest.json of another tool's
    (d / "foreign-manifest" / "src").mkdir()
    (d / "foreign-manifest" / "src" / "thesis.tex").write_text("the user's")
    (d / "foreign-manifest" / "manifest.json").write_text('{"name": "my-web-app"}')
    (d / "added").mkdir()                 # a result of wadc's to which the user added a file
    (d / "added" / "wac.npz").write_text("old result")
    _as_wadcs(d / "added")
    (d / "added" / "my-notes.md").write_text("the user's")
    (d / "added" / ".DS_Store").write_text("a file browser's")     # not counted: only my-notes.md is named
    (d / "nested").mkdir()                # a result of wadc's holding a folder of the user's with its own manifest
    (d / "nested" / "wac.npz").write_text("old result")
    _as_wadcs(d / "nested")
    (d / "nested" / "mine").mkdir()
    (d / "nested" / "mine" / "manifest.json").write_text("{}")
    return f


W = "kundur-wind --scenario case2-fault --t-end 0.3"
CLI = [
    # options: ranges, finiteness, combinations
    ("t-end zero", "simulate kundur-textbook --t-end 0", 2, "--t-end must be a finite number > 0"),
    ("t-end negative", "simulate kundur-textbook --t-end -5", 2, "--t-end must be a finite number > 0"),
    ("t-end inf", "simulate kundur-textbook --t-end inf", 2, "got inf"),
    ("t-end nan", "simulate kundur-textbook --t-end nan", 2, "got nan"),
    ("t-end huge", "simulate kundur-textbook --t-end 1e7", 2, "GiB"),
    ("step zero", "simulate kundur-textbook --step 0", 2, "--step must be a finite number > 0"),
    ("step negative", "simulate kundur-textbook --step -0.01", 2, "--step must be"),
    ("step nan", "simulate kundur-textbook --step nan", 2, "--step must be"),
    ("step too long", "simulate kundur-textbook --step 0.5", 2, "at most 0.1"),
    ("step > t-end", "simulate kundur-textbook --step 0.05 --t-end 0.01", 2, "longer than --t-end"),
    ("max-angle zero", "simulate kundur-textbook --max-angle 0", 2, "--max-angle"),
    ("seed negative (train)", "train --seed -1 --out {dir}/s", 2, "--seed must be an integer"),
    ("seed negative (reproduce)", "reproduce --seed -1 --out {dir}/s", 2, "--seed must be an integer"),
    ("fmax", "eig kundur-textbook --fmax nan", 2, "--fmax"),
    ("n-dominant", "eig kundur-textbook --n-dominant 0", 2, "--n-dominant"),
    ("controller + variant", f"simulate {W} --controller pss --variant no-pss", 2, "--variant cannot be combined"),
    ("controller + step", f"simulate {W} --controller pss --step 0.05", 2, "--step cannot be changed"),
    ("controller + max-angle", f"simulate {W} --controller pss --max-angle 90", 2, "--max-angle is not used"),
    ("controller unknown", f"simulate {W} --controller lqg", 2, "unknown; one of none"),
    ("sb3 without weights", f"simulate {W} --controller sb3", 2, "needs --weights (train them with: wadc train --sb3)"),
    ("sb3 with critic weights", f"simulate {W} --controller sb3 --weights {{good}}/wac.npz", 2, "policy"),
    ("controller on other case", "simulate kundur-textbook --controller pss --scenario fault-bus8", 2,
     "use the case kundur-wind"),
    ("controller without scenario", "simulate kundur-wind --controller pss", 2, "needs a --scenario"),
    ("controller bad scenario", "simulate kundur-wind --controller pss --scenario nope", 2, "scenario 'nope'"),
    ("weights without wac", f"simulate {W} --controller pss --weights {{good}}/wac.npz", 2,
     "--weights is used only with"),
    ("weights without controller", "simulate kundur-textbook --weights {good}/wac.npz", 2,
     "--weights is used only with"),
    ("wac without weights", f"simulate {W} --controller wac", 2, "needs --weights"),
    ("reproduce weights + seed", "reproduce --weights {good} --seed 3 --out {dir}/r", 2, "--seed sets the training"),
    ("reproduce weights + quick", "reproduce --weights {good} --quick --out {dir}/r", 2, "--quick sets the training"),
    ("reproduce weights is a file", "reproduce --weights {good}/wac.npz --out {dir}/r", 2, "must be a folder"),
    ("markup in variant", "eig kundur-textbook --variant [/x]", 2, "variant '[/x]': not defined"),
    ("markup in case name", "pf [bold]nope", 2, "[bold]nope"),
    # output paths: checked before any work
    ("out bad suffix", "simulate kundur-textbook --t-end 0.1 --out {dir}/res.xlsx", 2, "unknown suffix '.xlsx'"),
    ("out is a folder", "simulate kundur-textbook --t-end 0.1 --out {dir}/folder.csv", 2, "is a folder"),
    ("out folder", "simulate kundur-textbook --t-end 0.1 --out {dir}/full", 2, "unknown suffix"),
    ("out not writable", "simulate kundur-textbook --t-end 0.1 --out {dir}/blocker/res.csv", 2, "is a file"),
    ("out exists", "simulate kundur-textbook --t-end 0.1 --out {dir}/existing.parquet", 2, "pass --force"),
    ("train out is a file", "train --quick --out {dir}/blocker", 2, "is a file"),
    ("train out holds results", "train --quick --out {dir}/full", 2, "already holds results"),
    ("reproduce out holds results", "reproduce --quick --out {dir}/full", 2, "already holds results"),
    ("reproduce weights inside out", "reproduce --weights {held} --out {dir}/holder --force", 2, "inside --out"),
    ("train out is the user's folder", "train --quick --out {dir}/foreign --force", 2, "not a folder wadc wrote"),
    ("reproduce out is the user's folder", "reproduce --quick --out {dir}/foreign --force", 2,
     "not a folder wadc wrote"),
    ("train out holds another tool's manifest.json", "train --quick --out {dir}/foreign-manifest --force", 2,
     "its manifest.json is not one wadc wrote"),
    ("evaluate out is wadc's with a file the user added", "evaluate --quick --out {dir}/added --force", 2,
     "it holds 1 file(s) wadc did not write there: my-notes.md"),
    ("evaluate out is wadc's with the user's folder in it", "evaluate --quick --out {dir}/nested --force", 2,
     "it holds 1 file(s) wadc did not write there: mine/manifest.json"),
    ("import-andes bad suffix", "import-andes x.xlsx --out {dir}/c.yaml", 2, "unknown suffix '.yaml'"),
    ("import-andes missing", "import-andes {dir}/nope.xlsx --out {dir}/c.toml", 2, "no such file"),
    ("import-andes dyr without raw", "import-andes {dir}/late.json --dyr {dir}/late.json --out {dir}/c.toml", 2,
     "--dyr goes with a PSS/E .raw file"),
    # weights identity and integrity
    ("wac with no-wind weights", f"simulate {W} --controller wac --weights {{good}}/wac-no-wind.npz", 2,
     "'wac-no-wind' weights, but --controller wac needs 'wac'"),
    ("no-wind with wac weights", f"simulate {W} --controller wac-no-wind --weights {{good}}/wac.npz", 2,
     "'wac' weights, but --controller wac-no-wind"),
    ("weights of another system", f"simulate {W} --controller wac --weights {{dir}}/othersys.npz", 2,
     "trained on another system"),
    ("weights of another kind", f"simulate {W} --controller wac --weights {{dir}}/lqr.npz", 2, "'lqr' controller"),
    ("weights truncated", f"simulate {W} --controller wac --weights {{dir}}/truncated.npz", 2, "not a readable .npz"),
    ("weights empty", f"simulate {W} --controller wac --weights {{dir}}/empty.npz", 2, "empty file"),
    ("weights missing", f"simulate {W} --controller wac --weights {{dir}}/none.npz", 2, "no such weights file"),
    ("weights object array", f"simulate {W} --controller wac --weights {{dir}}/object.npz", 2, "object array"),
    ("weights int dtype", f"simulate {W} --controller wac --weights {{dir}}/int.npz", 2, "expected floats"),
    ("weights tampered", f"simulate {W} --controller wac --weights {{dir}}/tampered.npz", 2, "checksum mismatch"),
    ("weights version", f"simulate {W} --controller wac --weights {{dir}}/version.npz", 2, "format version 99"),
    ("weights gamma", f"simulate {W} --controller wac --weights {{dir}}/gamma.npz", 2, "gamma must be in"),
    ("weights hidden", f"simulate {W} --controller wac --weights {{dir}}/hidden.npz", 2, "field 'hidden'"),
    ("weights old format", f"simulate {W} --controller wac --weights {{dir}}/old.npz", 2, "older wadc"),
    ("weights .npy", f"simulate {W} --controller wac --weights {{dir}}/single.npz", 2, "single .npy"),
    ("weights a text file", f"simulate {W} --controller wac --weights {{dir}}/text.npz", 2,
     "not an .npz archive (it starts with b'hell')"),
    ("weights PK then noise", f"simulate {W} --controller wac --weights {{dir}}/pk.npz", 2, "not an .npz archive"),
    ("weights member not .npy", f"simulate {W} --controller wac --weights {{dir}}/member.npz", 2,
     "member.npz: member '__header__' is not a .npy array (not a wadc weights file)\n"),
    ("sb3 policy member not .npy", "simulate kundur-wind --controller sb3 --scenario case1-vref --weights "
     "{dir}/member-sb3.npz", 2, "member 'config_json' is not a .npy array"),
    ("reproduce swapped weights", "reproduce --weights {swapped} --out {dir}/r1", 2, "'wac-no-wind' weights"),
    ("reproduce mixed weights", "reproduce --weights {mixed} --out {dir}/r2", 2, "different training runs"),
    # cases and events
    ("duplicate branch id", "pf {dir}/dup_branch.json", 2, "duplicate id"),
    ("case is a folder", "pf {dir}/folder.csv", 2, "is a folder"),
    ("case of unknown type", "pf {dir}/blocker", 2, "unknown case file type"),
    ("case not UTF-8", "pf {dir}/binary.toml", 2, "not a UTF-8 text file"),
    ("parameter change H = 0", "simulate {dir}/h0.json --scenario bad", 2, "field 'H': must be > 0"),
    ("parameter change H < 0", "simulate {dir}/hneg.json --scenario bad", 2, "field 'H': must be > 0"),
    ("event after scenario end", "pf {dir}/late.json", 2, "after the scenario's t_end"),
    ("event after --t-end", "simulate kundur-textbook --scenario fault-bus8 --t-end 0.2", 0, "not applied"),
    # the gust's wind series ends at 18 s: a controlled run's metrics need its end (a series counts by its last time)
    ("run ends before the disturbance, controlled", "simulate kundur-wind --controller pss --scenario wind-gust "
     "--t-end 3", 2, "disturbance ends (18 s); run to at least 19 s"),
    # numerics
    ("loss of synchronism", "simulate kundur-textbook --variant st1a-pss --scenario fault-bus8 --t-end 1.5 "
     "--max-angle 20", 2, "loss of synchronism at t = 1."),
    # a working control: the identity checks do not refuse matching weights
    ("controller run too short", f"simulate {W} --controller pss", 2, "run to at least 2.3 s"),
    ("matching weights", "simulate kundur-wind --scenario case2-fault --t-end 2.4 --controller wac --weights "
     "{good}/wac.npz", 0, "peak_control_pu"),
    ("the LQG baseline", "simulate kundur-wind --scenario case2-fault --t-end 2.4 --controller lqr", 0,
     "peak_control_pu"),
]


@pytest.mark.parametrize("args, code, fragment", [c[1:] for c in CLI], ids=[c[0] for c in CLI])
def test_cli_bad_input(files, args, code, fragment):
    argv = [a.format(**files) for a in args.split()]
    r = runner.invoke(app, argv)
    # an uncaught exception is invisible in r.output under CliRunner: it shows up here instead
    assert isinstance(r.exception, SystemExit) or r.exception is None, repr(r.exception)
    assert r.exit_code == code, r.output
    if fragment:
        assert fragment in r.output, r.output


def test_existing_result_is_kept_without_force(files):
    assert (files["dir"] / "existing.parquet").read_bytes() == b"old result"
    assert (files["dir"] / "full" / "old.txt").read_text() == "old result"
    assert (files["dir"] / "foreign" / "notes.txt").read_text() == "the user's"     # --force or not
    assert (files["dir"] / "foreign-manifest" / "src" / "thesis.tex").read_text() == "the user's"
    assert (files["dir"] / "added" / "my-notes.md").read_text() == "the user's"
    assert [p.name for p in files["dir"].iterdir() if ".partial-" in p.name] == []


# ---- the Python API ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pss():
    return build_system(load_case("kundur-textbook", variant="st1a-pss"))


def test_an_inertia_too_large_to_weigh_is_refused():
    """2 H S overflowing to inf turned the loss-of-synchronism check into NaN (a runaway machine was missed)."""
    raw = load_case("kundur-textbook", variant="st1a-pss").model_dump(by_alias=True, exclude={"source", "variant"})
    raw["generator"][0]["machine"]["H"] = 1e308
    with pytest.raises(ValueError, match="machine G1: its inertia 2 H S .* is not a finite number"):
        Simulator(build_system(case_from_dict(raw)))


def test_non_finite_inputs_are_refused(pss):
    sim = Simulator(pss)
    for v in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError, match="must be finite"):
            sim.set("G1.exc.vaux", v)
    with pytest.raises(ValueError, match="max_angle_deg"):
        Simulator(pss, max_angle_deg=-1.0)
    with pytest.raises(ValueError, match="must be finite"):
        sim.run(float("inf"))


def test_a_non_finite_value_that_gets_in_stops_the_run(pss):
    """Even past ``set`` (here written straight into the signal vector) NaN cannot run on silently."""
    sim = Simulator(pss)
    sim.advance(0.2)
    sim.w[pss.input_slots["G1.exc.vaux"]] = np.nan
    with pytest.raises(SimulationDiverged, match="not finite") as err:
        sim.advance(0.5)
    res = err.value.results
    assert len(res) > 10 and np.isfinite(res.Z).all() and np.isfinite(res.W).all()


def test_loss_of_synchronism_is_reported_with_the_results(pss):
    """A 1 s fault at bus 8 pole-slips G3/G4 (about 970 deg against the COI by t = 5 s when unchecked)."""
    sim = Simulator(pss)
    sim.add(BusFault(8, 1.0, 2.0))
    with pytest.raises(LossOfSynchronism) as err:
        sim.run(5.0)
    e = err.value
    assert isinstance(e, SimulationDiverged) and 1.0 < e.time < 5.0
    assert e.machine in ("G3", "G4") and abs(e.angle_deg) > 180
    assert len(e.results) > 100 and e.results.t[-1] >= e.time
    # a long run stops within simulator.CHECK_SPAN_S of the slip, not at its end (it integrated all 200 s)
    from wadc.sim import simulator
    long = Simulator(pss)
    long.add(BusFault(8, 1.0, 2.0))
    with pytest.raises(LossOfSynchronism) as err:
        long.run(200.0)
    assert err.value.time < 5.0 and err.value.results.t[-1] <= 2.0 + simulator.CHECK_SPAN_S + 1e-6
    # a cleared fault of 0.1 s stays in synchronism: no false alarm
    ok = Simulator(pss)
    ok.add(BusFault(8, 0.2, 0.3))
    assert ok.run(1.0).t[-1] == 1.0


def test_parameter_changes_follow_the_case_rules(pss):
    sim = Simulator(pss)
    for value in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="field 'H'"):
            sim.add(ParameterChange("G1", "H", value, 0.1))
    with pytest.raises(KeyError, match="derived"):
        sim.add(ParameterChange("G1", "wb", 1.0, 0.1))


def test_non_finite_event_values_are_refused_when_added(pss):
    from wadc.sim.events import InputPulse, InputStep
    sim = Simulator(pss)
    for ev in (InputStep("G1.exc.vref", float("nan"), 0.1), InputPulse("G1.exc.vref", float("inf"), 0.1, 0.1),
               InputPulse("G1.exc.vref", 0.1, 0.1, float("inf"))):
        with pytest.raises(ValueError, match="not finite|duration"):
            sim.add(ev)


def test_a_parameter_change_reaches_the_network_matrix():
    """Raising a constant-impedance load by 0.5 pu is the same as connecting a 0.5 pu conductance (at V0 = 1
    pu base of the load) at its bus: the network must see the change, not only the load's table."""
    raw = load_case("kundur-textbook", variant="manual").model_dump(by_alias=True, exclude={"source", "variant"})
    for ld in raw["load"]:
        ld["p_zip"] = {"z": 1.0, "i": 0.0, "p": 0.0}
        ld["q_zip"] = {"z": 1.0, "i": 0.0, "p": 0.0}
    system = build_system(case_from_dict(raw))
    inst = next(i for i in system.instances if i.model.name == "ZIPLOAD")
    P0, V0 = inst.values["P0"], inst.values["V0"]
    a, b = Simulator(system), Simulator(system)
    a.add(ParameterChange(inst.name, "P0", P0 + 0.5, 0.2))
    b.add(BusFault(system.bus_ids[inst.bus], 0.2, None, r=V0 ** 2 / 0.5, x=0.0))
    ra, rb = a.run(1.0), b.run(1.0)
    nx = system.nx
    assert np.abs(ra.Z[-1, nx:] - rb.Z[0, nx:]).max() > 1e-3          # the change moved the voltages
    assert np.abs(ra.Z[:, nx:] - rb.Z[:, nx:]).max() < 1e-8


def test_a_parameter_change_stays_in_its_simulator(pss):
    """One run's parameter change must not leak into the system or into the next run on it."""
    ref = Simulator(pss)
    ref.add(BusFault(8, 0.1, 0.15))
    before = ref.run(0.5).Z[-1].copy()
    changed = Simulator(pss)
    changed.add(ParameterChange("G1", "H", 1.0, 0.05), BusFault(8, 0.1, 0.15))
    moved = changed.run(0.5).Z[-1]
    again = Simulator(pss)
    again.add(BusFault(8, 0.1, 0.15))
    assert np.abs(moved - before).max() > 1e-4 and np.array_equal(again.run(0.5).Z[-1], before)


def test_events_after_the_end_are_listed(pss):
    sim = Simulator(pss)
    sim.add(BusFault(8, 0.5, 0.6))
    sim.run(0.2)
    assert len(sim.warnings) == 2 and all("not applied" in w for w in sim.warnings)


def test_duplicate_ids_of_every_kind():
    raw = load_case("kundur-textbook").model_dump(by_alias=True, exclude={"source", "variant"})
    for section, k1, k2, fragment in (("line", 2, 3, "branch"), ("transformer", 0, 1, "branch"),
                                      ("load", 0, 1, "duplicate load id")):
        data = json.loads(json.dumps(raw))
        data[section][k1]["id"] = "X"
        data[section][k2]["id"] = "X"
        with pytest.raises(CaseError, match=fragment):
            case_from_dict(data, "dup.toml")
    data = json.loads(json.dumps(raw))
    data["line"][0]["id"] = "X"
    data["transformer"][0]["id"] = "X"       # lines and transformers share one namespace (branch ids)
    with pytest.raises(CaseError, match="duplicate id"):
        case_from_dict(data, "dup.toml")


def test_pmu_latency_longer_than_the_run_is_logged():
    from wadc.control.loop import NoWideArea, run_closed_loop
    from wadc.measurements.pmu import PMUConfig
    system = build_system(load_case(STUDY_CASE))
    sim = Simulator(system, step=1 / 240)
    log = run_closed_loop(sim, NoWideArea(), 0.1, pmu=PMUConfig(latency=0.5))
    assert any("latency" in reason for _, reason in log.fallbacks)


def test_the_report_describes_the_weights_used(files, tmp_path):
    from wadc.studies.reproduce import load_controllers, training_report
    out = tmp_path / "out"
    (out / "weights").mkdir(parents=True)
    (out / "weights" / "training.json").write_text(json.dumps({"wac": {"run_id": "stale", "cost_trained": -1}}))
    ctrls = load_controllers(files["good"])
    assert training_report(out, files["good"], ctrls)["wac"]["run_id"] == "r1"
    assert training_report(out, None, {})["wac"]["run_id"] == "stale"      # trained in this run: its own
    other = tmp_path / "other"
    other.mkdir()
    for f in ("wac.npz", "wac-no-wind.npz"):
        (other / f).write_bytes((files["good"] / f).read_bytes())
    (other / "training.json").write_text(json.dumps({"wac": {"run_id": "r9"}, "wac-no-wind": {"run_id": "r9"}}))
    with pytest.raises(WeightsError, match="another training run"):
        training_report(out, other, load_controllers(other))


def test_weights_identity_in_the_api(files):
    ctrl = AdaptiveCriticWAC.load(files["good"] / "wac-no-wind.npz")
    assert ctrl.label == "wac-no-wind" and ctrl.config.wind is False
    with pytest.raises(WeightsError, match="needs 'wac' weights"):
        AdaptiveCriticWAC.load(files["good"] / "wac-no-wind.npz", label="wac")
    with pytest.raises(WeightsError, match="drive"):
        AdaptiveCriticWAC.load(files["good"] / "wac-no-wind.npz", channels=AdaptiveCriticWAC(acd_config("wac")[0]).channels)
    with pytest.raises(WeightsError, match="must be finite floats"):
        save_weights(files["dir"] / "x.npz", Weights("acd", {"a": np.array([np.nan])}))


# ---- outputs ------------------------------------------------------------------------------------------

def test_interrupted_output_leaves_the_previous_result(tmp_path):
    out = tmp_path / "res"
    with OutputFolder(out, "test", {}, force=False) as tmp:
        (tmp / "a.txt").write_text("first")
    with pytest.raises(KeyboardInterrupt):
        with OutputFolder(out, "test", {}, force=True) as tmp:
            (tmp / "a.txt").write_text("second, half written")
            raise KeyboardInterrupt
    assert (out / "a.txt").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res"]
    with pytest.raises(OutputError, match="--force"):
        with OutputFolder(out, "test", {}):
            pass
    with OutputFolder(out, "test", {"x": 1}, seed=5, force=True) as tmp:
        (tmp / "b.txt").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt", "manifest.json"]   # never mixed with the old
    man = json.loads((out / "manifest.json").read_text())
    assert man["command"] == "test" and man["seed"] == 5 and man["complete"] and "wadc" in man["versions"]
    assert set(man["files"]) == {"b.txt"}


def test_an_interrupted_command_keeps_the_previous_result(tmp_path, monkeypatch):
    import wadc.studies.reproduce as rep
    out = tmp_path / "weights"
    out.mkdir()
    (out / "wac.npz").write_text("previous run")
    _as_wadcs(out)

    def interrupted(folder, **kwargs):
        (folder / "wac.npz").write_text("half of a new run")
        raise KeyboardInterrupt
    monkeypatch.setattr(rep, "train_controllers", interrupted)
    r = runner.invoke(app, ["train", "--out", str(out), "--force"])
    assert r.exit_code == 130 and "interrupted" in r.output
    assert (out / "wac.npz").read_text() == "previous run"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["weights"]


def test_the_current_folder_is_never_an_output_folder(tmp_path, monkeypatch):
    """`--out .` (or a folder above the current one) would be moved aside and replaced: refused before any
    work, even when it is a result folder of wadc's and --force is given."""
    work = tmp_path / "project"
    work.mkdir()
    (work / "manifest.json").write_text("{}")
    (work / "mine.txt").write_text("keep")
    monkeypatch.chdir(work)
    for out in (".", str(work), str(tmp_path)):
        r = runner.invoke(app, ["train", "--quick", "--out", out, "--force"])
        assert r.exit_code == 2 and "is the current folder or holds it" in r.output, r.output
    assert sorted(p.name for p in work.iterdir()) == ["manifest.json", "mine.txt"]


def test_hints_with_brackets_print_as_written(monkeypatch, tmp_path):
    import wadc.io.andes_import as ai
    from wadc.errors import WadcError

    def missing(*args, **kwargs):
        raise WadcError("the ANDES importer needs ANDES: pip install 'wadc[andes]'")
    monkeypatch.setattr(ai, "import_andes", missing)
    src = tmp_path / "case.xlsx"
    src.write_bytes(b"x")
    r = runner.invoke(app, ["import-andes", str(src), "--out", str(tmp_path / "c.toml")])
    assert r.exit_code == 2 and "pip install 'wadc[andes]'" in r.output


def test_an_interrupt_while_the_manifest_is_made_keeps_the_old_file_and_manifest(tmp_path, monkeypatch):
    """The new file and its manifest replace the old pair together: an interrupt after the data is written
    but before its manifest is ready (git, checksums: seconds for a large file) leaves the old pair."""
    import wadc.io.output as output
    out = tmp_path / "run.csv"
    assert runner.invoke(app, ["simulate", "kundur-textbook", "--t-end", "0.1", "--out", str(out)]).exit_code == 0
    before = (out.read_bytes(), (tmp_path / "run.csv.manifest.json").read_bytes())

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(output, "manifest", interrupted)
    r = runner.invoke(app, ["simulate", "kundur-textbook", "--t-end", "0.2", "--out", str(out), "--force"])
    assert r.exit_code == 130 and "unchanged" in r.output
    assert (out.read_bytes(), (tmp_path / "run.csv.manifest.json").read_bytes()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.csv", "run.csv.manifest.json"]


def test_islands_and_dead_buses_are_warned_of_and_kept_in_the_manifest(tmp_path):
    raw = load_case("kundur-textbook").model_dump(by_alias=True, exclude={"source", "variant"})
    raw["scenarios"] = {"cut": {"t_end": 1.0, "events": [
        {"type": "branch_trip", "branch": "T1", "t": 0.2},            # G1 alone in its island
        {"type": "branch_trip", "branch": "L6-7", "t": 0.3},          # bus 7 (and its load) cut off from all
        {"type": "branch_trip", "branch": "L7-8a", "t": 0.3}, {"type": "branch_trip", "branch": "L7-8b", "t": 0.3}]}}
    path = tmp_path / "cut.json"
    path.write_text(json.dumps(raw))
    out = tmp_path / "cut.csv"
    r = runner.invoke(app, ["simulate", str(path), "--scenario", "cut", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    warnings = json.loads(r.stdout)["warnings"]
    assert any("islands with machines G1 | G2, G3, G4" in w for w in warnings), warnings
    assert any("bus(es) 7 cut off from every synchronous machine" in w for w in warnings), warnings
    assert json.loads((tmp_path / "cut.csv.manifest.json").read_text())["warnings"] == warnings


def test_result_files_follow_the_umask_and_carry_a_manifest(tmp_path):
    old = os.umask(0o022)
    try:
        out = tmp_path / "run.csv"
        r = runner.invoke(app, ["simulate", "kundur-textbook", "--t-end", "0.1", "--out", str(out)])
        assert r.exit_code == 0, r.output
        assert stat.S_IMODE(out.stat().st_mode) == 0o644
        man = json.loads((tmp_path / "run.csv.manifest.json").read_text())
        from wadc.io.output import sha256_file
        assert man["command"] == "simulate" and man["files"]["run.csv"] == sha256_file(out)
        assert man["options"]["t_end"] == 0.1
        r = runner.invoke(app, ["simulate", "kundur-textbook", "--t-end", "0.2", "--out", str(out), "--force"])
        assert r.exit_code == 0, r.output
        man = json.loads((tmp_path / "run.csv.manifest.json").read_text())
        assert man["options"]["t_end"] == 0.2 and man["complete"] is True and "stopped" not in man
    finally:
        os.umask(old)


def test_a_run_that_stops_early_saves_its_results_with_a_manifest_that_says_so(tmp_path):
    out = tmp_path / "los.parquet"
    r = runner.invoke(app, ["simulate", "kundur-textbook", "--variant", "st1a-pss", "--scenario", "fault-bus8",
                            "--t-end", "1.5", "--max-angle", "20", "--out", str(out)])
    assert r.exit_code == 2 and "saved to" in r.output, r.output
    man = json.loads((tmp_path / "los.parquet.manifest.json").read_text())
    assert man["complete"] is False and man["stopped"].startswith("loss of synchronism at t = 1."), man
    import pandas as pd
    assert pd.read_parquet(out)["t"].iloc[-1] < 1.5


def test_loss_of_synchronism_is_judged_within_each_island(pss):
    """Tripping T1 islands G1 with no load (ANDES's kundur_gentrip does the same to its G1): G1 then
    accelerates freely, hundreds of degrees away from the others within seconds, which is not a loss of
    synchronism of the system; G2-G4 stay together and the run must go on, naming the islands. The same
    swing of G1 with T1 in service would be one."""
    sim = Simulator(pss)
    sim.add(BranchTrip("T1", 1.0))
    res = sim.run(6.0)
    assert res.t[-1] == 6.0
    assert any("islands" in w and "G1 |" in w for w in sim.warnings), sim.warnings
    d1 = np.degrees(res["G1.delta"] - res["G2.delta"])
    assert np.abs(d1).max() > 180          # the islanded machine did drift past the limit
    # G2-G4 against their own centre of inertia stay well inside it
    d = np.degrees(np.column_stack([res[f"G{i}.delta"] for i in (2, 3, 4)]))
    assert np.abs(d - d.mean(axis=1, keepdims=True)).max() < 90
    # the one-island shortcut of the check (one centre of inertia by a dot product) is off once the network
    # has split: its system-wide weights could pass a point where one island's machines are out of step
    assert sim._coi_w is None
    # reclosed onto one network again, the whole system is checked against one centre of inertia
    again = Simulator(pss)
    again.add(BranchTrip("T1", 1.0, 1.1))
    assert again.run(2.0).t[-1] == 2.0 and not any("islands" in w for w in again.warnings[1:])
    assert again._coi_w is not None


def test_import_andes_of_a_corrupt_file_names_the_file_and_the_reader_error(tmp_path):
    pytest.importorskip("andes")
    for name, content in (("bad.xlsx", b"garbage"), ("bad.json", b'{"x":')):
        (tmp_path / name).write_bytes(content)
        r = runner.invoke(app, ["import-andes", str(tmp_path / name), "--out", str(tmp_path / "c.toml")])
        assert r.exit_code == 2 and f"invalid case {tmp_path / name}" in r.output, r.output
        assert "ANDES could not read this file" in r.output and not (tmp_path / "c.toml").exists()
