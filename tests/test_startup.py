"""Start-up cost of the command line: heavy modules stay unimported until a command needs them."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("matplotlib", "pandas", "dask", "torch", "scipy.optimize", "andes", "pyarrow")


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


def test_warmup_compiles_every_warmup_case():
    from typer.testing import CliRunner

    from wadc.cli import WARMUP_CASES, app
    r = CliRunner().invoke(app, ["warmup"])
    assert r.exit_code == 0, r.output
    assert "numba kernels" in r.output and "kernels ready in" in r.output
    for name, _ in WARMUP_CASES:
        assert name in r.output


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
