"""Whole-process times of the ``wadc`` command line, paired with ANDES in the same run.

    python benchmarks/startup.py --json [--repeats 5] [--first-runs 1]

What a user meets: one process per call, start-up and output included. Measured (medians of --repeats
paired runs, commands interleaved, each run once first so that the numba cache, ANDES's generated code
and the OS file cache are warm for both tools; the ratio is the median of the paired ratios):

- ``wadc --help`` (with ``andes --help``) and ``wadc cases`` (no ANDES counterpart);
- ``wadc simulate`` on ANDES's kundur_full (imported once with ``wadc import-andes``, its Toggle
  disabled), 10 s with a three-phase fault at bus 8 (xf = 1e-4 pu, 1.0-1.1 s), time series saved
  to parquet, after ``wadc warmup`` (its kernels compiled ahead of time, wadc.sim.aot: no numba, no
  scipy); and the same on numba's cached kernels (``WADC_AOT=0``: what a user who never ran
  ``wadc warmup`` gets, or one without a C compiler);
- ``andes run -r tds --tf 10`` on the same case (ANDES's xlsx with the same Fault added and the
  Toggle out of service), with its default outputs (the .lst/.npz time series) written;
- ``wadc simulate kundur-wind --scenario case2-fault`` (the paper's system with its wind farm; no
  ANDES counterpart): simulated seconds per wall second of the whole process;
- the first run: the same two commands with nothing compiled (wadc: an empty ``NUMBA_CACHE_DIR``, so
  the kernels of the case's own models are compiled; ANDES: an empty ``HOME``, so it generates its code
  again);
- ``wadc warmup`` with nothing compiled (every model's kernels at once; no ANDES counterpart).

Each command gets its target of issue 11 and whether it is met.

Every process runs with Python's bytecode cache on (``PYTHONDONTWRITEBYTECODE`` removed from the
environment, as on a user's machine, where an install compiles it or the first import writes it): with
it set, wadc's sources (an editable install) and ANDES's generated code were compiled from source by
every process, 0.1 s of a warm ``wadc simulate``. The first runs keep the bytecode: what an install
ships is not what they measure.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CASE = "kundur/kundur_full.xlsx"
T_END = 10.0
FAULT = {"bus": 8, "tf": 1.0, "tc": 1.1, "xf": 1e-4, "rf": 0.0}


def prepare(work: Path) -> tuple[Path, Path]:
    """The same study for both tools: wadc's imported case with a fault scenario, ANDES's xlsx with the Fault."""
    import andes
    from andes.io import xlsx

    from wadc.io.andes_import import import_andes, write_case
    andes.config_logger(stream_level=40)
    raw = import_andes(andes.get_case(CASE))
    raw["scenarios"] = {"fault-bus8": {"description": "three-phase fault at bus 8, 1.0-1.1 s", "t_end": T_END,
                                       "events": [{"type": "bus_fault", "bus": FAULT["bus"], "t_on": FAULT["tf"],
                                                   "t_off": FAULT["tc"], "r": FAULT["rf"], "x": FAULT["xf"]}]}}
    case = write_case(raw, work / "kundur_full.json")
    ss = andes.load(andes.get_case(CASE), setup=False, no_output=True, default_config=True)
    ss.add("Fault", dict(FAULT))
    ss.Toggle.u.v = [0] * ss.Toggle.n   # the stock case trips a line at 2 s; this study has the fault only
    xl = work / "kundur_full_fault.xlsx"
    xlsx.write(ss, str(xl), overwrite=True)
    return case, xl


def base_env() -> dict:
    """This environment with the bytecode cache on (see the module's docstring)."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def timed(cmd: list[str], cwd: Path, env: dict | None = None) -> tuple[float, float]:
    """Wall time and CPU time (user + system, the process and its children) of one process."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                          env=base_env() if env is None else env)
    dt = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return dt, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def wall(cmd: list[str], cwd: Path, env: dict | None = None) -> float:
    return timed(cmd, cwd, env)[0]


def first_run_env(tool: str, root: Path) -> dict:
    """An environment in which the tool finds none of its compiled code: wadc's numba kernels go to an
    empty NUMBA_CACHE_DIR; ANDES generates its code (~/.andes/pycode) under an empty HOME."""
    root.mkdir(parents=True)
    if tool == "wadc":                 # wadc's own cache (ahead-of-time kernels, pivots) then lives under it too
        return {**{k: v for k, v in base_env().items() if k != "WADC_CACHE_DIR"}, "NUMBA_CACHE_DIR": str(root)}
    return {**base_env(), "HOME": str(root)}


BUDGET = {"help": ("wadc_s", 0.5), "cases": ("wadc_s", 0.5), "first_run": ("wadc_s", 15.0),
          "simulate": ("ratio", 5.0), "simulate_jit": ("ratio", 5.0)}
WIND_SCENARIO = "case2-fault"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one line of JSON")
    ap.add_argument("--repeats", type=int, default=5, help="paired repeats of the warm commands")
    ap.add_argument("--first-runs", type=int, default=1, help="paired first runs (each compiles everything)")
    args = ap.parse_args()

    bindir = Path(sys.executable).parent
    wadc = [sys.executable, "-m", "wadc"]
    andes_cli = [str(bindir / "andes")] if (bindir / "andes").exists() else [sys.executable, "-m", "andes"]
    runs: dict[str, dict[str, list[float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        case, xl = prepare(work)
        simulate = wadc + ["simulate", str(case), "--scenario", "fault-bus8", "--t-end", str(T_END),
                           "--out", str(work / "run.parquet"), "--force", "--quiet"]
        andes_tds = andes_cli + ["run", str(xl), "-r", "tds", "--tf", str(T_END), "-o", str(work)]
        pairs = {"help": (wadc + ["--help"], andes_cli + ["--help"]),
                 "cases": (wadc + ["cases"], None),          # ANDES has no listing of its cases
                 "simulate": (simulate, andes_tds),
                 # the paper's system through the CLI (DFIG farm, its own scenario; no ANDES counterpart)
                 "simulate_wind": (wadc + ["simulate", "kundur-wind", "--scenario", WIND_SCENARIO, "--quiet"], None)}
        # wadc's own cache (ahead-of-time kernels, pivot sequences) private to this run, built by warmup
        warm = {**base_env(), "WADC_CACHE_DIR": str(work / "wadc-cache"), "WADC_AOT": "1"}
        envs = {k: warm for k in pairs}
        pairs["simulate_jit"] = (simulate, andes_tds)
        envs["simulate_jit"] = {**warm, "WADC_AOT": "0"}
        wall(wadc + ["warmup"], work, warm)
        for k, (w, a) in pairs.items():   # warm: numba cache, ANDES's generated code, OS file cache
            wall(w, work, envs[k])
            if a:
                wall(a, work)
        runs = {k: {"wadc": [], "andes": []} for k in pairs}
        for _ in range(args.repeats):     # interleaved, so that load on the machine hits both alike
            for k, (w, a) in pairs.items():
                runs[k]["wadc"].append(wall(w, work, envs[k]))
                if a:
                    runs[k]["andes"].append(wall(a, work))
        runs["first_run"] = {"wadc": [], "andes": []}
        runs["warmup"] = {"wadc": [], "andes": []}
        cpu: dict[str, list[float]] = {"wadc": [], "andes": []}
        for i in range(args.first_runs):
            for tool, cmd in (("wadc", simulate), ("andes", andes_tds)):
                w, c = timed(cmd, work, first_run_env(tool, work / f"{tool}-first{i}"))
                runs["first_run"][tool].append(w)
                cpu[tool].append(c)
            # every model's kernels by numba, then ahead of time (NUMBA_CACHE_DIR holds both caches)
            runs["warmup"]["wadc"].append(wall(wadc + ["warmup"], work, first_run_env("wadc", work / f"warm{i}")))
    commands = {}
    for k, r in runs.items():
        if not r["wadc"]:              # --first-runs 0
            continue
        row = {"wadc_s": statistics.median(r["wadc"]), "wadc_runs_s": r["wadc"]}
        if r["andes"]:
            row |= {"andes_s": statistics.median(r["andes"]), "andes_runs_s": r["andes"],
                    "ratio": statistics.median(a / w for w, a in zip(r["wadc"], r["andes"]))}
        if k in BUDGET:
            what, limit = BUDGET[k]
            row["target"] = f"{what} {'>=' if what == 'ratio' else '<'} {limit:g}"
            row["met"] = row[what] >= limit if what == "ratio" else row[what] < limit
        commands[k] = row
    if cpu["wadc"]:
        commands["first_run"] |= {"wadc_cpu_s": statistics.median(cpu["wadc"]), "wadc_cpu_runs_s": cpu["wadc"],
                                  "andes_cpu_s": statistics.median(cpu["andes"]), "andes_cpu_runs_s": cpu["andes"]}
    from wadc.case.loader import load_case
    horizon = load_case("kundur-wind").scenarios[WIND_SCENARIO].t_end
    commands["simulate_wind"]["simulated_s_per_wall_s"] = horizon / commands["simulate_wind"]["wadc_s"]
    out = {"case": "kundur_full", "disturbance": "bus 8 fault 1.0-1.1 s", "t_end_s": T_END,
           "repeats": args.repeats, "first_runs": args.first_runs, "cpu_count": os.cpu_count(),
           "load_average": os.getloadavg(), "commands": commands}
    if args.json:
        print(json.dumps(out))
    else:
        for k, row in commands.items():
            andes = f"andes {row['andes_s']:6.2f} s  ratio {row['ratio']:5.2f}" if "andes_s" in row else ""
            verdict = f"target {row['target']}: {'met' if row['met'] else 'NOT met'}" if "target" in row else \
                f"{row['simulated_s_per_wall_s']:.1f} simulated s per wall s" if "simulated_s_per_wall_s" in row else ""
            print(f"{k:14s} wadc {row['wadc_s']:6.2f} s  {andes:32s} {verdict}")


if __name__ == "__main__":
    main()
