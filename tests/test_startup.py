"""Start-up cost of the command line: heavy modules stay unimported until a command needs them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

HEAVY = ("matplotlib", "pandas", "dask", "torch", "scipy.optimize", "andes", "pyarrow", "pyarrow.parquet", "pyarrow.fs",
         "rich")


def _loaded_after(code: str) -> set[str]:
    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_cli_import_is_light():
    assert _loaded_after("import wadc.cli") == set()


def test_simulation_path_needs_no_optimiser_or_dataframes():
    # building and running a case without wind must not pull scipy.optimize (the wind model's Cp optimum)
    # nor pandas (results are saved straight through pyarrow)
    loaded = _loaded_after(
        "from wadc.case.loader import load_case\n"
        "from wadc.sim.simulator import Simulator\n"
        "from wadc.sim.system import build_system\n"
        "sim = Simulator(build_system(load_case('kundur-textbook')), step=0.01)\n"
        "sim.advance(0.02)\n"
        "import tempfile, pathlib\n"
        "sim.results().save(pathlib.Path(tempfile.mkdtemp()) / 'r.parquet')\n")
    assert loaded <= {"pyarrow"}, loaded


def test_parquet_without_pandas_matches_dataframe(tmp_path):
    import pandas as pd

    from wadc.case.loader import load_case
    from wadc.sim.simulator import Simulator
    from wadc.sim.system import build_system
    sim = Simulator(build_system(load_case("kundur-textbook")), step=0.01)
    sim.advance(0.05)
    res = sim.results()
    path = res.save(tmp_path / "r.parquet")
    back = pd.read_parquet(path)
    pd.testing.assert_frame_equal(back, res.to_pandas().reset_index())


def test_parquet_writer_without_pyarrow_parquet_writes_its_bytes(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from wadc.sim.results import write_parquet
    table = pa.table({"t": np.linspace(0.0, 10.0, 2001), "G1.omega": np.sin(np.arange(2001.0)) * 1e-3})
    write_parquet(table, tmp_path / "a.parquet")
    pq.write_table(table, tmp_path / "b.parquet")
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()


def test_parquet_writer_falls_back_when_pyarrows_private_writer_moved(tmp_path, monkeypatch):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from wadc.sim import results
    table = pa.table({"t": np.linspace(0.0, 1.0, 11)})
    pq.write_table(table, tmp_path / "b.parquet")
    monkeypatch.setitem(sys.modules, "pyarrow._parquet", None)      # its import now fails
    monkeypatch.delattr(pa, "_parquet", raising=False)
    results.write_parquet(table, tmp_path / "a.parquet")
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()


def _cache_state(env: dict) -> tuple[bool, str, str]:
    """(stale cache dropped, the DAE kernels' cache folder, the model kernels' one), as numba resolves them."""
    code = ("from wadc.sim import dae\nfrom wadc.models import machines\n"
            "print(dae.CACHE_REBUILT, dae.CACHE_DIR, machines.genrou_output._cache._cache_path, sep='\\n')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    rebuilt, where, models = out.stdout.strip().splitlines()
    return rebuilt == "True", where, models


def test_stale_kernel_cache_is_found_where_numba_keeps_it_and_dropped(tmp_path):
    import os
    from pathlib import Path

    from wadc.sim.kernel_cache import STAMP
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    rebuilt, where, models = _cache_state(env)
    cache, models = Path(where), Path(models)
    assert not rebuilt and cache.is_relative_to(tmp_path)      # numba's folder, not the source tree's
    models.mkdir(parents=True, exist_ok=True)
    # kernels cached against other sources: the DAE's own and a model's (numba would still load both)
    (cache / STAMP).write_text("digest of older model sources")
    stale = [cache / "dae.integrate-1.py311.nbi", models / "exciters.st1a_output-1.py311.nbc"]
    foreign = models / "notwadc.f-1.py311.nbi"                # not a wadc kernel module: left alone
    for f in stale + [foreign]:
        f.write_bytes(b"old")
    assert _cache_state(env)[0]
    assert not any(f.exists() for f in stale) and foreign.exists()
    for f in stale:
        f.write_bytes(b"compiled against the current sources")
    assert not _cache_state(env)[0] and all(f.exists() for f in stale)   # a current cache is kept


def test_kernel_digest_covers_every_linked_source():
    # the DAE kernels link the model kernels and the sparse LU; the model kernels inline base.py's and
    # machines.py's helpers: an edit of any of them must invalidate the cache
    import inspect
    from pathlib import Path

    from wadc.sim import dae, kernel_cache
    sources = {p.resolve() for p in kernel_cache.kernel_sources()}
    linked = {Path(inspect.getfile(v.py_func)).resolve() for v in vars(dae).values() if hasattr(v, "py_func")}
    assert len(linked) > 5 and linked <= sources
    assert {"base.py", "machines.py", "sparse.py", "dae.py"} <= {p.name for p in sources}
    assert {m.__name__ for m in kernel_cache.kernel_modules()} >= {"wadc.models.base", "wadc.sim.sparse"}


def test_kernel_digest_is_the_same_whatever_was_imported_first():
    code = "import {}\nfrom wadc.sim import kernel_cache\nprint(kernel_cache.source_digest())"
    digests = {subprocess.run([sys.executable, "-c", code.format(m)], capture_output=True, text=True,
                              check=True).stdout.strip() for m in ("wadc.models.registry", "wadc.sim.sparse")}
    assert len(digests) == 1


def test_cached_kernel_is_recognised(tmp_path):
    import os
    code = ("import numpy as np\nfrom wadc.sim import dae, kernel_cache as k\nbefore = k.is_cached(dae.max_abs)\n"
            "dae.max_abs(np.ones(3), 0, 3)\nprint(before, k.is_cached(dae.max_abs))")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert out.stdout.split() == ["False", "True"]
    out = subprocess.run([sys.executable, "-c", "from wadc.sim import dae, kernel_cache as k; "
                          "print(k.is_cached(dae.max_abs))"], capture_output=True, text=True, check=True, env=env)
    assert out.stdout.strip() == "True"          # found by the next process


@pytest.mark.parametrize("args", [["simulate", "kundur-textbook", "--t-end", "0.05", "--quiet"],
                                  ["eig", "kundur-textbook", "--fmax", "0.1"]])
def test_commands_say_when_they_compile(monkeypatch, args):
    from typer.testing import CliRunner

    from wadc.cli import app
    from wadc.sim import kernel_cache
    monkeypatch.setattr(kernel_cache, "is_cached", lambda *d: False)
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "compiling the simulator's numba kernels" in r.output and "wadc warmup" in r.output
    monkeypatch.setattr(kernel_cache, "is_cached", lambda *d: True)
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0 and "compiling" not in r.output


def _can_build_extensions() -> bool:
    import os
    import shutil
    import sysconfig
    return os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")) and \
        any(shutil.which(c) for c in ("cc", "gcc"))


@pytest.fixture(scope="module")
def aot_build(tmp_path_factory):
    """``wadc warmup`` in a process of its own, its ahead-of-time module in a folder of the test's."""
    import os
    if not _can_build_extensions():
        pytest.skip("no C compiler or no Python headers: the ahead-of-time kernels cannot be built here")
    where = tmp_path_factory.mktemp("wadc-cache")
    env = {**os.environ, "WADC_CACHE_DIR": str(where), "WADC_AOT": "1"}
    r = subprocess.run([sys.executable, "-m", "wadc", "warmup"], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    return where / "aot", r.stderr


def test_warmup_without_a_compiler_keeps_numbas_kernels(tmp_path):
    import os
    env = {**os.environ, "WADC_CACHE_DIR": str(tmp_path), "WADC_AOT": "1", "CC": str(tmp_path / "no-such-cc")}
    r = subprocess.run([sys.executable, "-m", "wadc", "warmup"], capture_output=True, text=True, env=env)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    notice = [ln for ln in r.stderr.splitlines() if "not built" in ln]
    assert len(notice) == 1 and "numba's kernels serve" in notice[0] and "kernels ready in" in r.stderr
    assert not list(tmp_path.glob("aot/*.json"))


def test_warmup_compiles_every_warmup_case(aot_build):
    from wadc.cli import WARMUP_CASES
    from wadc.sim import aot, kernel_cache
    folder, output = aot_build
    assert "numba kernels" in output and "kernels ready in" in output
    for name, _ in WARMUP_CASES:
        assert name in output
    assert "ahead-of-time kernels ready in" in output
    meta = json.loads((folder / f"{aot.module_name()}.json").read_text())
    assert meta["digest"] == kernel_cache.source_digest() and (folder / meta["file"]).exists()
    # every entry point of both modules, each for the signature the warm-up cases called it with
    assert {(e["module"], e["entry"]) for e in meta["exports"]} == {(m, n) for m, ns in aot.ENTRIES.items() for n in ns}


def test_python_m_wadc_is_the_command():
    run = [sys.executable, "-m", "wadc"]
    r = subprocess.run(run + ["--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "simulate" in r.stdout and "warmup" in r.stdout
    r = subprocess.run(run + ["simulate", "no-such-case"], capture_output=True, text=True)
    assert r.returncode == 2 and "error:" in r.stderr and "no-such-case" in r.stderr and "Traceback" not in r.stderr


def test_cases_lists_what_the_validated_cases_hold():
    from typer.testing import CliRunner

    from wadc.case.loader import bundled_cases, load_case
    from wadc.cli import app
    r = CliRunner().invoke(app, ["cases"])
    assert r.exit_code == 0, r.output
    expected = []
    for name in bundled_cases():
        c = load_case(name)
        expected.append(f"{name}: {c.system.description}")
        expected += [f"  variant  {v}: {spec.description}" for v, spec in c.variants.items()]
        expected += [f"  scenario {s}: {spec.description}" for s, spec in c.scenarios.items()]
    assert r.output.split() == " ".join(expected).split()       # rich wraps long lines at the terminal width


# a case run on its own set of kernels: the textbook case (GENROU and ZIPLOAD tables only), a bus fault
_CASE_RUN = """
import json, os, sys
from wadc.case.loader import load_case
from wadc.models import exciters, machines, wind
from wadc.sim import dae, kernel_cache
from wadc.sim.events import BusFault
from wadc.sim.simulator import Simulator
from wadc.sim.system import build_system
from wadc import _jit
from wadc.cli import _allow_quick_compile
_allow_quick_compile()                # as `wadc simulate` (WADC_FIRST_COMPILE)
system = build_system(load_case("kundur-textbook"))
mod = dae.kernels(system.tabs(), system.sparse)
cached = kernel_cache.is_cached(*(getattr(mod, k) for k in dae.ENTRIES))
sim = Simulator(system, step=0.01)
sim.add(BusFault(bus=8, t_on=0.05, t_off=0.1))
sim.advance(0.3)
from numba.core import config
print(json.dumps({"module": mod.__name__, "file": mod.__file__, "cached_before": cached,
                  "quick": _jit.quick_active(), "opt": int(config.OPT), "cache": mod.integrate._cache._cache_path,
                  "stamp": str(dae.CACHE_DIR),
                  "compiled": {k.py_func.__name__: len(k.signatures) for k in (
                      machines.genrou_output, exciters.st1a_output, exciters.dcexc_deriv, wind.dfig_output,
                      mod.rhs_jacobian, mod.lu_factor, mod.rhs_jacobian_sparse)},
                  "z": sim.z.tolist(), "w": sim.w.tolist(), "stats": sim.stats}))
"""


def _case_run(env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", _CASE_RUN], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_case_compiles_only_its_models_and_runs_as_on_the_complete_set(tmp_path):
    import os

    import numpy as np

    from wadc.case.loader import load_case
    from wadc.sim import dae
    from wadc.sim.events import BusFault
    from wadc.sim.simulator import Simulator
    from wadc.sim.system import build_system
    from wadc.sim import kernel_cache
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path), "WADC_KERNELS": "case", "WADC_CACHE_DIR": str(tmp_path / "wadc")}
    env.pop("WADC_FIRST_COMPILE", None)       # the default: a first run compiles quickly
    first = _case_run(env)
    assert first["module"].startswith(dae.SUBSET_PREFIX) and first["module"].endswith("s")   # sparse path
    assert not first["cached_before"]
    # compiled unoptimised into a numba cache of its own, checked against the sources; the full-speed one untouched
    quick = tmp_path / "wadc" / "numba-quick"
    assert first["quick"] and first["opt"] == 0 and Path(first["cache"]).is_relative_to(quick)
    assert (Path(first["stamp"]) / kernel_cache.STAMP).read_text() == kernel_cache.source_digest()
    assert Path(first["stamp"]).is_relative_to(quick)
    assert [p for p in tmp_path.rglob("*.nbi") if not p.is_relative_to(quick)] == []
    assert list(quick.rglob(f"{first['module']}.integrate-*.nbi"))
    # the case's own models and the sparse path are compiled; other models and the dense LU are not
    assert first["compiled"] == {"genrou_output": 1, "st1a_output": 0, "dcexc_deriv": 0, "dfig_output": 0,
                                 "rhs_jacobian": 0, "lu_factor": 0, "rhs_jacobian_sparse": 1}
    src = Path(first["file"]).read_text()
    assert "genrou_deriv(tabs[0]" in src and "st1a_deriv(tabs" not in src and "SPARSE_ONLY = True" in src
    second = _case_run(env)                   # the next process loads them: not compiled again
    assert second["cached_before"] and second["module"] == first["module"] and second["quick"]
    # the same run on the complete set (this process, WADC_KERNELS=complete, at full optimisation): the same
    # numbers, bit for bit
    system = build_system(load_case("kundur-textbook"))
    assert dae.kernels(system.tabs(), system.sparse) is dae
    sim = Simulator(system, step=0.01)
    sim.add(BusFault(bus=8, t_on=0.05, t_off=0.1))
    sim.advance(0.3)
    assert np.array_equal(sim.z, first["z"]) and np.array_equal(sim.w, first["w"])
    assert sim.stats == first["stats"] == second["stats"]


def test_quick_compile_never_mixes_with_code_already_made(tmp_path):
    from numba.core import config

    from wadc import _jit
    from wadc.sim import dae
    dae.max_abs(np.ones(3), 0, 3)              # this process has compiled (or loaded) kernels
    with pytest.raises(RuntimeError, match="not allowed"):
        _jit.use_quick()
    _jit.allow_quick(tmp_path)
    try:
        before = (int(config.OPT), config.CACHE_DIR, dae.max_abs._cache._cache_path)
        assert _jit.use_quick() is None and not _jit.quick_active()
        assert (int(config.OPT), config.CACHE_DIR, dae.max_abs._cache._cache_path) == before
    finally:
        _jit.allow_quick(None)


def test_first_compile_mode_is_checked(monkeypatch):
    from typer.testing import CliRunner

    from wadc.cli import app
    monkeypatch.setenv("WADC_FIRST_COMPILE", "fast")
    r = CliRunner().invoke(app, ["simulate", "kundur-textbook", "--t-end", "0.05", "--quiet"])
    assert r.exit_code == 2 and "WADC_FIRST_COMPILE='fast'" in r.output and "Traceback" not in r.output


def test_generated_kernels_follow_the_sources_and_old_ones_are_removed(tmp_path, monkeypatch):
    from wadc.sim import dae, kernel_cache
    monkeypatch.setattr(dae, "CACHE_DIR", tmp_path)
    present = tuple(name in ("GENROU", "ZIPLOAD") for name in dae.TABLE_ORDER)
    names = []
    try:
        for digest in ("a" * 40, "b" * 40):     # the kernel sources before and after an edit
            monkeypatch.setattr(kernel_cache, "source_digest", lambda d=digest: d)
            mod = dae._subset(present, True)
            names.append(mod.__name__)
            cache = Path(mod.integrate._cache._cache_path)
            cache.mkdir(parents=True, exist_ok=True)
            (cache / f"{mod.__name__}.integrate-1.py311.nbi").write_bytes(b"index")
        old, new = names
        assert old != new and new.startswith(dae.SUBSET_PREFIX + "b" * 16)
        left = {p.name for p in (tmp_path / "generated").glob(f"{dae.SUBSET_PREFIX}*")} | \
            {p.name for p in cache.glob(f"{dae.SUBSET_PREFIX}*")}
        # Python's own bytecode of the current module sits in the same __pycache__ when bytecode is written
        left.discard(f"{new}.{sys.implementation.cache_tag}.pyc")
        assert left == {f"{new}.py", f"{new}.integrate-1.py311.nbi"}     # the old sources' module is gone
    finally:
        for n in names:
            sys.modules.pop(n, None)


def test_which_kernels_a_case_runs_on(tmp_path, monkeypatch):
    from wadc.sim import dae, kernel_cache
    monkeypatch.setattr(dae, "CACHE_DIR", tmp_path)
    monkeypatch.setenv("WADC_KERNELS", "case")
    present = tuple(name in ("GENROU", "ZIPLOAD") for name in dae.TABLE_ORDER)
    tabs = [((np.zeros((1 if p else 0, 2))), None) for p in present]
    ready = set()
    monkeypatch.setattr(kernel_cache, "is_cached", lambda *d: all(f.__module__ in ready for f in d))

    def choice():
        monkeypatch.setattr(dae, "_chosen", {})
        return dae.kernels(tabs, True)
    sub = dae._subset(present, True)
    assert choice() is sub                      # nothing compiled: only this case's models
    ready.add(dae.__name__)
    assert choice() is dae                      # after wadc warmup: load the complete set
    ready.add(sub.__name__)
    assert choice() is sub                      # both: the smaller
    with dae.complete_kernels():
        assert dae.kernels(tabs, True) is dae
    monkeypatch.setenv("WADC_KERNELS", "complete")
    assert choice() is dae
    assert dae.kernels([(np.zeros((1, 2)), None)] * len(present), False) is dae     # every model
    monkeypatch.setenv("WADC_KERNELS", "some")
    with pytest.raises(ValueError, match="WADC_KERNELS='some'"):
        choice()


def test_generator_refuses_an_evaluate_it_cannot_read(tmp_path, monkeypatch):
    from wadc.sim import dae
    src = Path(dae.__file__).read_text()
    bad = tmp_path / "dae.py"
    # two kernel calls on one line: the generator could not drop one without the other
    bad.write_text(src.replace("tgov1_output(tabs[5][0], tabs[5][1], x, V, w, Iinj)\n    ",
                               "tgov1_output(tabs[5][0], tabs[5][1], x, V, w, Iinj); "))
    monkeypatch.setattr(dae, "__file__", str(bad))
    with pytest.raises(RuntimeError, match="evaluate must call each table's output and deriv kernel once"):
        dae.subset_source((True,) * len(dae.TABLE_ORDER), True)


def test_wind_initialisation_without_scipy_optimize_finds_what_it_found():
    # the DFIG's Cp optimum and steady state (MPPT speed, or pitch above rated) by the model's own scalar
    # searches, against scipy.optimize's, which they replace (scipy.optimize stays out of a wind case's start-up)
    from scipy.optimize import brentq, minimize_scalar

    from wadc.models.wind import DFIG, cp_curve, cp_optimum
    r = minimize_scalar(lambda lam: -cp_curve(lam, 0.0), bounds=(2.0, 15.0), method="bounded",
                        options={"xatol": 1e-10})
    assert abs(cp_optimum()[0] - r.x) < 1e-9 and abs(cp_optimum()[1] + r.fun) < 1e-15
    values = {k: p.default for k, p in DFIG.params.items()}
    ctx = {"SnSb": 1.0, "fn": 60.0}
    c = {**values, **DFIG.derive(values, ctx)}
    V, Q = 1.02 + 0.05j, 0.1

    def mismatch(om, beta, P, wind):
        return DFIG.aero_power(c, om, beta, wind) - DFIG.electrical_state(c, V, P, Q, om)["Te"] * om
    regions = set()
    for wind in (8.5, 9.5, 10.5, 11.5, 12.5, 14.0, 16.0, 18.0):
        op = DFIG.operating_point(values, ctx, V, wind, Q)
        if op["beta"] == 0.0:
            ref = brentq(lambda om: mismatch(om, 0.0, c["k_opt"] * om ** 3, wind), c["omega_min"], c["omega_max"],
                         xtol=1e-13)
            assert abs(op["omega"] - ref) < 1e-12
            regions.add("mppt")
        else:
            ref = brentq(lambda b: mismatch(c["omega_max"], b, op["P"], wind), 0.0, c["beta_max"], xtol=1e-12)
            assert abs(op["beta"] - ref) < 1e-11 and op["omega"] == c["omega_max"]
            regions.add("pitch")
    assert regions == {"mppt", "pitch"}


def test_a_wind_case_starts_without_scipy_optimize():
    loaded = _loaded_after("from wadc.case.loader import load_case\nfrom wadc.sim.system import build_system\n"
                           "build_system(load_case('kundur-wind'))\n")
    assert "scipy.optimize" not in loaded


# --- ahead-of-time kernels (wadc.sim.aot) ------------------------------------------------------------------

_AOT_RUN = """
import json, sys
from wadc.case.loader import load_case
from wadc.sim.events import BusFault
from wadc.sim.simulator import Simulator
from wadc.sim.system import build_system
system = build_system(load_case("kundur-textbook"))
sim = Simulator(system, step=0.01)
sim.add(BusFault(bus=8, t_on=0.05, t_off=0.1))
sim.advance(0.3)
print(json.dumps({"module": sim._kernels.__name__, "z": sim.z.tolist(), "w": sim.w.tolist(), "stats": sim.stats,
                  "numba": "numba" in sys.modules}))
"""


def _aot_run(folder: Path) -> tuple[dict, str]:
    import os
    env = {**os.environ, "WADC_CACHE_DIR": str(folder.parent), "WADC_AOT": "1"}
    out = subprocess.run([sys.executable, "-c", _AOT_RUN], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


def _jit_run() -> dict:
    from wadc.case.loader import load_case
    from wadc.sim import dae
    from wadc.sim.events import BusFault
    from wadc.sim.simulator import Simulator
    from wadc.sim.system import build_system
    system = build_system(load_case("kundur-textbook"))
    sim = Simulator(system, step=0.01)
    assert sim._kernels is dae                    # this process: numba's complete set (WADC_AOT=0, conftest)
    sim.add(BusFault(bus=8, t_on=0.05, t_off=0.1))
    sim.advance(0.3)
    return {"z": sim.z.tolist(), "w": sim.w.tolist(), "stats": sim.stats}


def test_ahead_of_time_run_is_numbas_bit_for_bit_without_numba(aot_build):
    from wadc.sim import aot
    run, err = _aot_run(aot_build[0])
    assert run["module"] == aot.module_name() and not run["numba"] and "wadc:" not in err
    ref = _jit_run()
    assert run["z"] == ref["z"] and run["w"] == ref["w"] and run["stats"] == ref["stats"]


def test_ahead_of_time_simulate_command_imports_neither_numba_scipy_rich_nor_pyarrow_parquet(aot_build, tmp_path):
    import os
    probe = ("import sys\nfrom wadc.cli import app\ncli = 'numba' in sys.modules or 'scipy' in sys.modules\n"
             f"sys.argv = ['wadc', 'simulate', 'kundur-textbook', '--t-end', '0.2', '--out', {str(tmp_path / 'r.parquet')!r}, "
             "'--quiet', '--force']\ntry:\n    app()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
             "print(cli, sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'scipy', 'rich') or "
             "m in ('pyarrow.parquet', 'pyarrow.fs'))[:3])")
    env = {**os.environ, "WADC_CACHE_DIR": str(aot_build[0].parent), "WADC_AOT": "1"}
    # the first run of a case may need SuperLU's choice of pivots; a repeated run reads it back
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env)
        assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-2:] == ["False", "[]"], out.stdout
    assert (tmp_path / "r.parquet").exists()


def _copy(folder: Path, to: Path) -> Path:
    import shutil
    shutil.copytree(folder, to / "aot")
    return to / "aot"


def test_stale_ahead_of_time_module_is_refused(aot_build, tmp_path):
    from wadc.sim import aot
    ref = _jit_run()
    # built for other kernel sources: the manifest's digest (under the current name), or only another name
    folder = _copy(aot_build[0], tmp_path / "a")
    manifest = folder / f"{aot.module_name()}.json"
    meta = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**meta, "digest": "0" * 40}))
    run, err = _aot_run(folder)
    assert run["module"] == "wadc.sim.dae" and run["numba"] and "built for other sources" in err
    assert run["z"] == ref["z"]
    folder = _copy(aot_build[0], tmp_path / "b")
    for f in folder.iterdir():
        f.rename(folder / f.name.replace(aot.module_name(), aot.PREFIX + "0" * 16))
    run, err = _aot_run(folder)
    assert run["module"] == "wadc.sim.dae" and "built for other kernel sources" in err
    assert run["z"] == ref["z"]


def test_broken_ahead_of_time_module_falls_back_to_numba(aot_build, tmp_path):
    from wadc.sim import aot
    folder = _copy(aot_build[0], tmp_path)
    meta = json.loads((folder / f"{aot.module_name()}.json").read_text())
    (folder / meta["file"]).write_bytes(b"not an extension module")
    run, err = _aot_run(folder)
    assert run["module"] == "wadc.sim.dae" and run["numba"] and "could not be loaded" in err
    assert err.count("\n") == 1                       # one line, no traceback
    assert run["z"] == _jit_run()["z"]


def test_ahead_of_time_calls_are_type_checked(capsys):
    # a pycc wrapper reads any array as the type it was compiled for: the guard must tell the types apart
    # exactly as numba's typing does, and send anything else to numba's kernel
    import numba

    from wadc.sim import aot
    a = np.zeros((3, 4))
    ro = np.zeros(3)
    ro.flags.writeable = False
    values = [a, a.T, a[:, ::2], np.zeros(3, dtype=np.int64), np.zeros(3, dtype=complex), ro, np.zeros((0, 5)),
              (a, np.zeros(2, dtype=np.int64)), 1.5, np.float64(2.0), 3, np.int64(4), True]
    keys = [aot.value_key(v) for v in values]
    assert keys == [aot.type_key(numba.typeof(v)) for v in values]
    assert len(set(keys[:6] + keys[7:9])) == 8              # arrays and tuples differ in every respect ...
    assert keys[6] == keys[0]                               # ... but an empty table is typed as a full one
    calls = []
    entry = aot.Entry("f", {(aot.value_key(a),): lambda x: calls.append("aot")}, lambda x: calls.append("numba"))
    entry(np.ones((3, 4)))
    entry(np.ones((4, 3)).T)                                # Fortran order: not the compiled variant
    entry(np.ones((3, 4), dtype=np.float32))
    assert calls == ["aot", "numba", "numba"]
    assert "no ahead-of-time variant" in capsys.readouterr().err


def test_ahead_of_time_array_keys_looked_up_equal_the_full_derivation():
    # value_key looks an array's key up by (dtype, ndim, flag bits): every kind of array must get the key the
    # full derivation (and numba's typing) gives, on the first call and on the looked-up ones after it
    import numba

    from wadc.sim import aot
    base = np.zeros((4, 6))
    ro = np.zeros((4, 6))
    ro.flags.writeable = False
    misaligned = np.frombuffer(np.zeros(8 * 7, dtype=np.uint8)[1:1 + 8 * 6], dtype=np.float64)
    arrays = [base, base.T, base[:, ::2], base[1], base[:, 1], ro, ro.T, np.zeros(5), np.zeros((0, 3)),
              np.zeros((2, 3, 4)), np.zeros(3, dtype=">f8"), np.zeros(3, dtype=np.int64), np.zeros(3, dtype=bool),
              np.zeros(3, dtype=complex), misaligned, np.zeros((3, 3), order="F")]
    assert not misaligned.flags.aligned
    aot._ARRAY_KEYS.clear()
    for rnd in range(2):
        for a in arrays:
            assert aot.value_key(a) == aot._value_key(a), (rnd, a.dtype, a.shape, a.flags)
    # numba does not type non-native byte orders, and types a misaligned array as aligned: wadc's key keeps it
    # apart (no compiled variant is aligned=False, so it goes to numba's kernel, which copes)
    supported = [a for a in arrays if a.dtype != ">f8" and a is not misaligned]
    assert [aot.value_key(a) for a in supported] == [aot.type_key(numba.typeof(a)) for a in supported]
    assert len({aot.value_key(a) for a in arrays}) == len(aot._ARRAY_KEYS) - 1 < len(arrays)
    for v, key in ((True, "bool"), (np.bool_(False), "bool"), (3, "int64"), (np.int64(3), "int64"),
                   (1.5, "float64"), (np.float64(1.5), "float64")):
        assert aot.value_key(v) == aot._value_key(v) == key


def test_ahead_of_time_tuple_keys_are_kept_per_tuple():
    # the simulator passes the same tuples (device tables, network, LU) at every call: their keys are kept,
    # each for its own tuple object (held, so its id is not reused), and equal the keys computed afresh
    from wadc.sim import aot
    a, i = np.zeros((2, 3)), np.zeros(2, dtype=np.int64)
    tabs = ((a, i), (a.T, i))
    first = aot.value_key(tabs)
    assert aot._TUPLE_KEYS[id(tabs)] == (tabs, first) and aot.value_key(tabs) is first
    assert first == aot._value_key(tabs) == aot.type_key(__import__("numba").typeof(tabs))
    other = ((a, i), (a, i))                               # the same shapes, another layout: its own key
    assert aot.value_key(other) != first
    for k in range(2 * aot.TUPLE_KEYS_KEPT):              # the kept keys stay few
        aot.value_key((np.zeros(k + 1),))
    assert len(aot._TUPLE_KEYS) <= aot.TUPLE_KEYS_KEPT


def test_kernels_import_without_numba():
    code = ("import sys\nimport wadc.cli, wadc.sim.simulator, wadc.sim.system, wadc.control.acd, wadc.analysis.energy\n"
            "from wadc.sim import dae\nprint('numba' in sys.modules, repr(dae.integrate).startswith('<kernel'))\n"
            "where = dae.CACHE_DIR\nprint(type(dae.integrate).__name__, where is not None, 'numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True", "CPUDispatcher", "True", "True"]


# --- a warm run without scipy -------------------------------------------------------------------------------

def test_scipy_free_builders_give_scipys_arrays():
    # the admittance CSR (values bit for bit: sums of the same entries in the same order) and the patterns,
    # against scipy's canonical format; npcc has rows of more than 16 entries (scipy's own construction)
    import scipy.sparse as sp

    from wadc.case.loader import bundled_cases, load_case
    from wadc.network.ybus import build_branches, shunt_admittance
    from wadc.sim.sparse import compressed_pattern
    rng = np.random.default_rng(3)
    for name in bundled_cases():
        c = load_case(name)
        br, nb = build_branches(c), len(c.bus)
        for on in (None, rng.uniform(size=br.f.size) > 0.3):
            diag = shunt_admittance(c)
            m = np.where(br.in_service if on is None else on, 1.0, 0.0)
            Y = sp.csr_matrix((np.concatenate([br.yff * m, br.yft * m, br.ytf * m, br.ytt * m, diag]),
                               (np.concatenate([br.f, br.f, br.t, br.t, np.arange(nb)]),
                                np.concatenate([br.f, br.t, br.f, br.t, np.arange(nb)]))), shape=(nb, nb), dtype=complex)
            Y.sum_duplicates()
            Y.sort_indices()
            yp, yj, yx = br.stamp_csr(nb, on, diag)
            assert np.array_equal(yp, Y.indptr) and np.array_equal(yj, Y.indices)
            assert yx.tobytes() == Y.data.tobytes(), name
    rows, cols = rng.integers(0, 40, 300), rng.integers(0, 40, 300)
    M = sp.csc_matrix((np.ones(300), (rows, cols)), shape=(40, 40))
    M.sum_duplicates()
    M.sort_indices()
    jp, ji = compressed_pattern(40, cols, rows)
    assert np.array_equal(jp, M.indptr) and np.array_equal(ji, M.indices)


def test_pivot_sequence_is_superlus_and_read_back(tmp_path, monkeypatch):
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from wadc.sim import sparse
    monkeypatch.setenv("WADC_CACHE_DIR", str(tmp_path))
    rng = np.random.default_rng(5)
    n = 30
    rows, cols = rng.integers(0, n, 120), rng.integers(0, n, 120)
    pattern = sparse.Pattern(n, rows, cols)
    values = rng.normal(size=pattern.nnz) + 5.0 * (pattern.ji == np.repeat(np.arange(n), np.diff(pattern.jp)))
    lu = spla.splu(sp.csc_matrix((values, pattern.ji, pattern.jp), shape=(n, n)), permc_spec="MMD_AT_PLUS_A",
                   diag_pivot_thresh=0.01)
    first = sparse.pivot_sequence(pattern, values)
    assert np.array_equal(first[0], lu.perm_r) and np.array_equal(first[1], lu.perm_c)
    (cached,) = (tmp_path / "pivots").glob("*.npy")

    def no_superlu(*a, **k):
        raise AssertionError("SuperLU called for a cached choice")
    monkeypatch.setattr(spla, "splu", no_superlu)
    again = sparse.pivot_sequence(pattern, values)
    assert all(np.array_equal(a, b) for a, b in zip(again, first))
    with pytest.raises(AssertionError, match="SuperLU called"):       # another matrix is not a cached one
        sparse.pivot_sequence(pattern, values * 1.5)
    monkeypatch.undo()
    monkeypatch.setenv("WADC_CACHE_DIR", str(tmp_path))
    # a damaged entry (not two permutations, or not a plain array) is chosen again, never trusted
    for bad in (np.zeros((2, n), dtype=np.int64), np.array([{"x": 1}], dtype=object)):
        np.save(cached, bad, allow_pickle=True)
        got = sparse.pivot_sequence(pattern, values)
        assert all(np.array_equal(a, b) for a, b in zip(got, first))
        assert np.array_equal(np.load(cached), np.stack(first))


def test_dense_power_flow_is_the_sparse_one(monkeypatch):
    from wadc.case.loader import bundled_cases, load_case
    from wadc.network import powerflow as pf
    for name in bundled_cases():
        c = load_case(name)
        assert len(c.bus) <= pf.DENSE_MAX_BUSES
        # a farm's output is the caller's to give (case_power_flow); any will do to compare the two solvers
        inj = np.full(len(c.bus), 0.01 + 0.0j) if c.wind_farm else None
        dense = pf.solve_power_flow(c, injections=inj)
        monkeypatch.setattr(pf, "DENSE_MAX_BUSES", 0)
        ref = pf.solve_power_flow(c, injections=inj)
        monkeypatch.undo()
        assert dense.iterations == ref.iterations and np.array_equal(dense.bus_type, ref.bus_type)
        assert np.abs(dense.V - ref.V).max() < 1e-13 and np.abs(dense.gen_q - ref.gen_q).max() < 1e-12, name


def test_a_full_pivot_cache_drops_its_oldest_choices_and_keeps_writing(tmp_path, monkeypatch):
    import os

    from wadc.sim import sparse
    monkeypatch.setenv("WADC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(sparse, "PIVOT_CACHE_MAX", 10)
    rng = np.random.default_rng(7)
    n = 12
    pattern = sparse.Pattern(n, rng.integers(0, n, 40), rng.integers(0, n, 40))
    base = rng.normal(size=pattern.nnz) + 5.0 * (pattern.ji == np.repeat(np.arange(n), np.diff(pattern.jp)))
    folder = tmp_path / "pivots"
    for k in range(10):                      # a training run's one-off matrices fill the cache
        sparse.pivot_sequence(pattern, base * (1.0 + 0.01 * k))
        newest = max(folder.glob("*.npy"), key=lambda f: f.stat().st_mtime)
        os.utime(newest, (1000.0 + k, 1000.0 + k))    # distinct ages whatever the file system's resolution
    oldest = min(folder.glob("*.npy"), key=lambda f: f.stat().st_mtime)
    sparse.pivot_sequence(pattern, base * 3.0)         # a new case's initial point is still written
    kept = list(folder.glob("*.npy"))
    assert len(kept) == 10 - 1 - 1 + 1 and not oldest.exists()
    assert max(kept, key=lambda f: f.stat().st_mtime).stat().st_mtime > 2000.0


def test_quick_compile_falls_back_when_numba_internals_moved(tmp_path):
    # use_quick swaps numba internals; a numba where that fails must give the ordinary compile, not a crash
    code = f"""
from wadc import _jit
numba = _jit.load_numba()
from numba.core import codegen, config, registry
context = registry.cpu_target.target_context
before = (int(config.OPT), config.CACHE_DIR, context._internal_codegen)
def moved(*a, **k):
    raise AttributeError("moved in this numba")
codegen.JITCPUCodegen = moved
_jit.allow_quick({str(tmp_path)!r})
assert _jit.use_quick() is None and not _jit.quick_active()
assert (int(config.OPT), config.CACHE_DIR, context._internal_codegen) == before
from wadc.sim import dae
import numpy as np
assert dae.max_abs(np.array([1.0, -2.0]), 0, 2) == (2.0, 1)    # compiles as ever
print("ok")
"""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "nc"))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_parquet_writer_of_an_unchecked_pyarrow_major_goes_through_pyarrow_parquet(tmp_path, monkeypatch):
    """A pyarrow major newer than results._PARQUET_SINCE knows may have moved write_table's defaults again (27
    did): its private writer is not used, the file is pyarrow.parquet's own."""
    import pyarrow as pa
    import pyarrow._parquet as private
    import pyarrow.parquet as pq

    from wadc.sim import results
    table = pa.table({"t": np.linspace(0.0, 1.0, 11)})
    pq.write_table(table, tmp_path / "b.parquet")

    real = private.ParquetWriter

    def writer(*a, **k):       # pyarrow.parquet's own writer calls it too: only wadc's direct use is refused
        if sys._getframe(1).f_globals.get("__name__") == "wadc.sim.results":
            raise AssertionError("the private writer was used")
        return real(*a, **k)
    monkeypatch.setattr(pa, "__version__", f"{max(results._PARQUET_SINCE) + 1}.0.0")
    monkeypatch.setattr(private, "ParquetWriter", writer)
    results.write_parquet(table, tmp_path / "a.parquet")
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()
