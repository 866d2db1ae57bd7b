"""ANDES's own simulation of a bus fault, and wadc's trajectories measured against it.

One piece shared by ``benchmarks/scale.py`` and the side-by-side tests (tests/test_andes_crosscheck.py):

    run = fault_run("ieee39/ieee39_full.xlsx", bus=16, t_end=4.0, step=1 / 120)
    speed, angle = trajectory_error(run, results)      # results: a wadc Results of the same disturbance

A bolted fault (``xf``, default 1e-4 pu) from ``t_on`` to ``t_off`` at ``bus`` is added to ANDES's case,
the case's own Toggles are taken out of service (so that the fault is the only disturbance), the power
flow is solved and ANDES's trapezoidal integrator runs at ``step`` (None: ANDES's default 1/30 s).
ANDES (GPL-3.0) is the optional extra ``andes`` and is imported only when a run is asked for.

Measures, over ANDES's time points (wadc's results interpolated onto them), all synchronous machines:
the largest rotor-speed difference divided by the largest speed deviation of the reference, and the
largest rotor-angle difference in degrees, angles taken relative to the first machine (so that a common
drift of the system frequency does not count).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from wadc.io.andes_import import _andes

MACHINE_MODELS = ("GENROU", "GENCLS")


@dataclass
class AndesRun:
    """ANDES's trajectories of every synchronous machine (columns in ``names`` order)."""

    t: np.ndarray
    names: list[str]
    omega: np.ndarray
    delta: np.ndarray
    bus: object                 # the faulted bus, as ANDES names it
    step: float
    wall_s: float               # ANDES's TDS.run alone
    cpu_s: float
    system: object              # the ANDES System, for models' own outputs


def machine_tracks(ss) -> tuple[list[str], list[int], list[int]]:
    """(names, omega columns, delta columns) of every synchronous machine in ANDES's state matrix."""
    names, om, de = [], [], []
    for mname in MACHINE_MODELS:
        m = getattr(ss, mname)
        if m.n:
            names += [str(n) for n in m.name.v]
            om += list(m.omega.a)
            de += list(m.delta.a)
    return names, om, de


def most_connected_bus(ss) -> object:
    """The bus with the most lines and no generator (ties: the first), as ANDES names it."""
    gen_buses = set(ss.PV.bus.v) | set(ss.Slack.bus.v)
    count: dict = {}
    for a, b in zip(ss.Line.bus1.v, ss.Line.bus2.v):
        for x in (a, b):
            count[x] = count.get(x, 0) + 1
    return max((b for b in ss.Bus.idx.v if b not in gen_buses), key=lambda b: (count.get(b, 0), -ss.Bus.idx.v.index(b)))


def fault_run(case: str, bus: object | None, t_end: float, step: float | None, t_on: float = 1.0,
              t_off: float = 1.1, xf: float = 1e-4, addfile: str | None = None,
              out_of_service: tuple[str, ...] = ()) -> AndesRun:
    """ANDES's simulation of ``case`` (a path, or a name in ANDES's case library) with a bus fault;
    ``bus=None`` faults :func:`most_connected_bus`. Every device of the models named in
    ``out_of_service`` is taken out of service (the models wadc's importer left out with
    ``skip_unsupported``, so that both engines simulate the same system)."""
    andes = _andes()
    path = andes.get_case(case) if not _exists(case) else case
    kw = {"addfile": addfile} if addfile else {}
    if bus is None:
        bus = most_connected_bus(andes.load(path, setup=True, no_output=True, default_config=True, **kw))
    ss = andes.load(path, setup=False, no_output=True, default_config=True, **kw)
    ss.add("Fault", {"bus": bus, "tf": t_on, "tc": t_off, "xf": xf, "rf": 0.0})
    ss.setup()
    if ss.Toggle.n:
        ss.Toggle.u.v[:] = 0
    for name in out_of_service:
        getattr(ss, name).u.v[:] = 0
    ss.PFlow.run()
    ss.TDS.config.tf = t_end
    ss.TDS.config.no_tqdm = 1
    if step is not None:
        ss.TDS.config.tstep = step
    w0, c0 = time.perf_counter(), time.process_time()
    ss.TDS.run()
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    names, om, de = machine_tracks(ss)
    ts = ss.dae.ts
    return AndesRun(t=np.asarray(ts.t), names=names, omega=np.asarray(ts.x[:, om]), delta=np.asarray(ts.x[:, de]),
                    bus=bus, step=float(ss.TDS.config.tstep), wall_s=wall, cpu_s=cpu, system=ss)


def andes_variant(case: str, edit, out) -> str:
    """A copy of an ANDES xlsx case (a path, or a name in ANDES's case library) with its sheets edited by
    ``edit(sheets)`` (dict sheet name -> DataFrame, indexed as ANDES writes them), written to ``out``: how a
    case is modified for both engines alike (a documented fix of its data, or a model put on a case that
    does not use it)."""
    import pandas as pd
    andes = _andes()
    path = case if _exists(case) else andes.get_case(case)
    sheets = pd.read_excel(path, sheet_name=None, index_col=0)
    edit(sheets)
    with pd.ExcelWriter(out) as xw:
        for name, df in sheets.items():
            df.to_excel(xw, sheet_name=name)
    return str(out)


def trajectory_error(ref: AndesRun, t: np.ndarray, omega: np.ndarray, delta: np.ndarray) -> tuple[float, float]:
    """(max speed difference / peak speed deviation of ``ref``, max relative-angle difference in deg) of
    trajectories (t, omega, delta; columns in ``ref.names`` order) against ``ref``."""
    om = np.column_stack([np.interp(ref.t, t, omega[:, k]) for k in range(omega.shape[1])])
    de = np.column_stack([np.interp(ref.t, t, delta[:, k]) for k in range(delta.shape[1])])
    peak = float(np.abs(ref.omega - 1.0).max())
    rel = (de - de[:, :1]) - (ref.delta - ref.delta[:, :1])
    return (float(np.abs(om - ref.omega).max() / peak) if peak > 0 else 0.0, float(np.degrees(np.abs(rel).max())))


def wadc_error(ref: AndesRun, results) -> tuple[float, float]:
    """:func:`trajectory_error` of a wadc Results (machines named as in ANDES, as the importer names them)."""
    omega = np.column_stack([results[f"{g}.omega"] for g in ref.names])
    delta = np.column_stack([results[f"{g}.delta"] for g in ref.names])
    return trajectory_error(ref, results.t, omega, delta)


def andes_error(ref: AndesRun, other: AndesRun) -> tuple[float, float]:
    """:func:`trajectory_error` of another ANDES run (e.g. at a coarser step) against ``ref``."""
    return trajectory_error(ref, other.t, other.omega, other.delta)


def _exists(path: str) -> bool:
    from pathlib import Path
    return Path(path).is_file()
