"""Start-up cost of the command line: heavy modules stay unimported until a command needs them."""

from __future__ import annotations

import json
import subprocess
import sys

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


def _cache_state(env: dict) -> tuple[bool, str]:
    code = "from wadc.sim import dae; print(dae.CACHE_REBUILT, dae.CACHE_DIR)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    rebuilt, where = out.stdout.split(maxsplit=1)
    return rebuilt == "True", where.strip()


def test_stale_kernel_cache_is_found_where_numba_keeps_it_and_dropped(tmp_path):
    import os
    from pathlib import Path
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    rebuilt, where = _cache_state(env)
    cache = Path(where)
    assert not rebuilt and cache.is_relative_to(tmp_path)      # numba's folder, not the source tree's
    # a kernel cached against other model sources
    (cache / "dae.models.sha1").write_text("digest of older model sources")
    stale = cache / "dae.integrate-1.py311.nbi"
    stale.write_bytes(b"old")
    assert _cache_state(env)[0] and not stale.exists()
    stale.write_bytes(b"compiled against the current sources")
    assert not _cache_state(env)[0] and stale.exists()           # a current cache is kept


def test_warmup_compiles_every_warmup_case():
    from typer.testing import CliRunner

    from wadc.cli import WARMUP_CASES, app
    r = CliRunner().invoke(app, ["warmup"])
    assert r.exit_code == 0, r.output
    assert "numba kernels" in r.output and "kernels ready in" in r.output
    for name, _ in WARMUP_CASES:
        assert name in r.output
