"""Whole-process times of the ``wadc`` command line, paired with ``andes run`` in the same run.

    python benchmarks/startup.py --json [--repeats 5]

What a user meets: one process per call, start-up and output included. Measured (median of --repeats,
each command run once first so that the numba cache and the OS file cache are warm for both tools):

- ``wadc --help`` and ``wadc cases``;
- ``wadc simulate`` on ANDES's kundur_full (imported once with ``wadc import-andes``, its Toggle
  disabled), 10 s with a three-phase fault at bus 8 (xf = 1e-4 pu, 1.0-1.1 s), time series saved
  to parquet;
- ``andes run -r tds --tf 10`` on the same case (ANDES's xlsx with the same Fault added and the
  Toggle out of service), with its default outputs (the .lst/.npz time series) written.
"""

from __future__ import annotations

import argparse
import json
import os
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


def wall(cmd: list[str], cwd: Path) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    dt = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one line of JSON")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    bindir = Path(sys.executable).parent
    wadc = [sys.executable, "-m", "wadc"]
    andes_cli = [str(bindir / "andes")] if (bindir / "andes").exists() else [sys.executable, "-m", "andes"]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        case, xl = prepare(work)
        cmds = {
            "wadc_help": wadc + ["--help"],
            "wadc_cases": wadc + ["cases"],
            "wadc_simulate": wadc + ["simulate", str(case), "--scenario", "fault-bus8", "--t-end", str(T_END),
                                     "--out", str(work / "run.parquet"), "--force", "--quiet"],
            "andes_run_tds": andes_cli + ["run", str(xl), "-r", "tds", "--tf", str(T_END), "-o", str(work)],
        }
        times: dict[str, list[float]] = {k: [] for k in cmds}
        for cmd in cmds.values():         # warm: numba cache, ANDES's generated code, OS file cache
            wall(cmd, work)
        for _ in range(args.repeats):     # interleaved, so that load on the machine hits all alike
            for k, cmd in cmds.items():
                times[k].append(wall(cmd, work))
    med = {k: statistics.median(v) for k, v in times.items()}
    out = {"case": "kundur_full", "disturbance": "bus 8 fault 1.0-1.1 s", "t_end_s": T_END,
           "repeats": args.repeats, "cpu_count": os.cpu_count(),
           **{f"{k}_s": v for k, v in med.items()},
           "speedup_simulate_vs_andes": med["andes_run_tds"] / med["wadc_simulate"]}
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:32s} {v}")


if __name__ == "__main__":
    main()
