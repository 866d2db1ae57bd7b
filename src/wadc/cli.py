"""The ``wadc`` command line.

Every option is checked before any work starts (ranges, finiteness, output paths and suffixes,
combinations a mode cannot honour). Every error a user can cause (a bad case or option, a diverging
run, unusable weights, an existing output without ``--force``) is printed as one clear message and
exits with status 2; anything else is a bug: one line and exit 1, the traceback with ``wadc --debug``.
Results are written atomically with a manifest (:mod:`wadc.io.output`).
"""

from __future__ import annotations

import functools
import json
import math
import sys
import time
from pathlib import Path
from typing import Optional, Tuple

import typer

from wadc.errors import SimulationDiverged, UsageError, WadcError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="wadc: wide-area damping control of wind-integrated power grids.")


class _Console:
    """rich's Console, made on first use: importing rich costs a warm ``wadc simulate`` more than its whole
    simulation (docs/benchmarks.md), and a run whose stderr is not a terminal prints only plain lines
    (:meth:`plain`), which need none of it."""

    def __init__(self, **options):
        self._options = options
        self._real = None

    def _console(self):
        if self._real is None:
            from rich.console import Console
            self._real = Console(**self._options)
        return self._real

    def plain(self, text: str) -> None:
        """``text`` as it is (no markup), one line; what rich prints for it when not on a terminal."""
        stream = sys.stderr if self._options.get("stderr") else sys.stdout
        if self._real is None and not stream.isatty():
            stream.write(text + "\n")
            stream.flush()
        else:
            self._console().print(escape(text))

    def __getattr__(self, name):
        return getattr(self._console(), name)


def escape(text: str) -> str:
    """rich's markup escape (rich imported when needed)."""
    from rich.markup import escape as rich_escape
    return rich_escape(text)


err_console = _Console(stderr=True, soft_wrap=True)   # messages unbroken, whatever the width
console = _Console()
_options = {"debug": False}

CONTROLLERS = ("none", "pss", "conv-wac", "conv-wac-mc", "lqr", "teacher", "sb3", "wac", "wac-no-wind")
WEIGHTED = ("wac", "wac-no-wind", "sb3")     # --controller keys that run on a --weights file
NOT_SAVED = "time series not saved (give --out run.parquet or run.csv to keep them)"
RESULT_SUFFIXES = (".parquet", ".csv")
MAX_RECORD_BYTES = 2 * 1024 ** 3      # a run whose record would exceed this is refused up front
# measured, docs/benchmarks.md
COMPILE_TIME = "30-60 s on two cores, more on a busy machine"
SUBSET_COMPILE_TIME = "10-20 s on two cores, more on a busy machine"
QUICK_COMPILE_TIME = "10-15 s on a free core, more on a busy machine"
QUICK_ENV = "WADC_FIRST_COMPILE"
QUICK_FOLDER = "numba-quick"          # in wadc's cache folder: a first run's unoptimised kernels
# Larger cases compile their first run at full speed: the compile costs the same whatever the size, while
# the unoptimised kernels' tenfold slower simulation grows with it (and lasts until `wadc warmup`).
QUICK_MAX_BUSES = 200
AOT_COMPILE_TIME = "15-30 s on two cores, more on a busy machine"


@app.callback()
def _main(debug: bool = typer.Option(False, "--debug", help="show the Python traceback of unexpected errors")):
    _options["debug"] = debug


def _error(message: str) -> None:
    err_console.print(f"[bold red]error:[/] {escape(message)}")


def _warn(message: str) -> None:
    err_console.print(f"[yellow]warning:[/] {escape(message)}")


def _friendly(fn):
    """The edge of every command: expected errors -> one message, exit 2; bugs -> one line, exit 1."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort):
            raise
        except WadcError as exc:                  # SimulationDiverged and LossOfSynchronism included
            _error(str(exc))
            raise typer.Exit(2) from None
        except (KeyError, ValueError) as exc:     # the API's deliberate errors: unknown names, bad arguments
            _error(str(exc.args[0]) if exc.args else repr(exc))
            raise typer.Exit(2) from None
        except BrokenPipeError:                   # the reader went away (wadc ... | head): nothing to say
            import os
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            _error("interrupted; no result was written (a previous result, if any, is unchanged)")
            raise typer.Exit(130) from None
        except Exception as exc:
            if _options["debug"]:
                raise
            _error(f"internal error ({type(exc).__name__}: {exc}); this is a bug in wadc. "
                   f"Run again with 'wadc --debug ...' for the traceback.")
            raise typer.Exit(1) from None
    return wrapper


def _positive(name: str, value: float | None, upper: float | None = None) -> None:
    if value is None:
        return
    if not (math.isfinite(value) and value > 0):
        raise UsageError(f"{name} must be a finite number > 0, got {value}")
    if upper is not None and value > upper:
        raise UsageError(f"{name} must be at most {upper:g}, got {value:g}")


def _check_teacher_gains(gains: tuple[float, float] | None) -> None:
    if gains is not None and not all(math.isfinite(k) and k >= 0 for k in gains):
        raise UsageError(f"--teacher-gains must be two finite numbers >= 0 (K_G on the exciters, K_P on the farms' "
                         f"P; the damping sign is the law's), got {' '.join(f'{k:g}' for k in gains)}")


TEACHER_GAINS_HELP = ("gains of the warm start's teacher law on the exciters and on the farms' P (default 20 20; "
                      "weights saved before the option existed used 10 10); saved with the weights")


def _seed(value: int | None) -> None:
    if value is not None and not 0 <= value < 2 ** 63:
        raise UsageError(f"--seed must be an integer in [0, 2^63), got {value}")


def _check_record_size(system, t_end: float, step: float) -> None:
    """A run whose recorded time series would not fit in memory is refused before it starts."""
    rows = t_end / step + 1
    size = 2 * rows * (system.n + system.w0.size + 1) * 8        # buffers grow by doubling
    if size > MAX_RECORD_BYTES:
        raise UsageError(f"--t-end {t_end:g} s with --step {step:g} s records about {size / 1024 ** 3:.3g} GiB "
                         f"(limit {MAX_RECORD_BYTES / 1024 ** 3:g} GiB); shorten the run or take a longer step")


def _announce_compile(*systems, entries: tuple | None = None) -> None:
    """A command about to run the simulator on ``systems`` (System objects, or None for the paper's study
    systems) tells the user when their kernels (``entries``, default all) will be compiled rather than
    loaded (the first run after an install, an upgrade or an edit of a model): otherwise seconds of
    silence look like a hang."""
    from wadc.sim import dae, kernel_cache
    entries = dae.ENTRIES if entries is None else entries
    if not systems or None in systems:
        systems = [s for s in systems if s is not None] + _study_systems()
    todo = {}
    for system in systems:
        mod = dae.kernels(system.tabs(), system.sparse)
        if kernel_cache.is_cached(*(getattr(mod, k) for k in entries)) is False:
            todo[mod.__name__] = (mod, system)
    from wadc import _jit
    if not todo:
        if _jit.quick_active():
            err_console.plain("running on the quickly compiled kernels of an earlier first run (the same numbers, "
                              "a slower simulation); 'wadc warmup' builds full-speed ones for every model")
        return
    why = "the kernel sources changed since they were cached; " if dae.CACHE_REBUILT else ""
    for mod, system in todo.values():
        if mod is dae:
            what, when = "for every model", COMPILE_TIME
        else:
            models = ", ".join(dae.tables_of(dae.present_tables(system.tabs())))
            what, when = f"for the models of {system.case.system.name}: {models}", SUBSET_COMPILE_TIME
        if _jit.quick_active() and mod is not dae:
            err_console.plain(f"first run: compiling the simulator's numba kernels {what} quickly, "
                              f"unoptimised ({why}once, {QUICK_COMPILE_TIME}; the same numbers, a simulation about "
                              f"ten times slower; later runs load them in about a second); 'wadc warmup' builds "
                              f"full-speed kernels for every model ({COMPILE_TIME}, then ahead of time), after "
                              f"which runs start in about half a second")
            continue
        err_console.plain(f"compiling the simulator's numba kernels {what} ({why}once, {when}; later runs "
                          f"load them from {dae.CACHE_DIR} in about a second; 'wadc warmup' compiles "
                          f"them for every model at once, {COMPILE_TIME})")


def _allow_quick_compile() -> None:
    """A one-off run may compile its uncached kernels unoptimised, in a cache of their own (wadc._jit);
    ``WADC_FIRST_COMPILE=full`` compiles them at full speed, as the long commands always do."""
    import os
    mode = os.environ.get(QUICK_ENV, "quick")
    if mode not in ("quick", "full"):
        raise UsageError(f"environment variable {QUICK_ENV}={mode!r}: expected 'quick' (a first run compiles its "
                         f"kernels unoptimised, the default) or 'full' (at full speed)")
    if mode == "quick":
        from wadc import _jit
        from wadc.sim import kernel_cache
        _jit.allow_quick(kernel_cache.user_cache() / QUICK_FOLDER)


def _study_systems() -> list:
    """The paper's study systems (with and without PSS), whose kernels train, reproduce and evaluate run."""
    from wadc.case.loader import load_case
    from wadc.sim.system import build_system
    from wadc.studies.paper import STUDY_CASE
    return [build_system(load_case(STUDY_CASE, variant=v)) for v in (None, "no-pss")]


def _load(case: str, variant: Optional[str]):
    from wadc.case.loader import load_case
    from wadc.sim.system import validate_case_devices
    c = load_case(case, variant=variant)
    validate_case_devices(c)
    return c


@app.command()
@_friendly
def cases() -> None:
    """List the bundled cases with their variants and scenarios."""
    from wadc.case.loader import bundled_cases, load_case
    for name in bundled_cases():
        c = load_case(name)
        console.print(f"[bold]{escape(name)}[/]: {escape(c.system.description)}")
        for v, spec in c.variants.items():
            console.print(f"  variant  [cyan]{escape(v)}[/]: {escape(spec.description)}")
        for s, spec in c.scenarios.items():
            console.print(f"  scenario [green]{escape(s)}[/]: {escape(spec.description)}")


@app.command()
@_friendly
def pf(case: str = typer.Argument(..., help="bundled case name or case file"),
       variant: Optional[str] = typer.Option(None, help="variant(s), e.g. st1a-pss or st1a-pss+governors"),
       as_json: bool = typer.Option(False, "--json", help="print JSON only"),
       q_limits: bool = typer.Option(True, "--q-limits/--no-q-limits",
                                     help="hold generators within q_min_mvar..q_max_mvar, switching a bus that "
                                          "reaches one to PQ (the simulations always do)")) -> None:
    """Solve the power flow and print bus voltages, generator and wind-farm outputs (the farms at what their
    model gives at their wind speed: the operating point simulations start from)."""
    from wadc.network.powerflow import bus_type_names
    from wadc.sim.system import case_power_flow
    c = _load(case, variant)
    res, farm_power = case_power_flow(c, enforce_q_limits=q_limits)
    types = bus_type_names(c, res)
    buses = [{"bus": b, "type": k, "v_pu": float(v), "angle_deg": float(a)}
             for b, k, v, a in zip(res.bus_ids, types, res.vm, res.va_deg)]
    bidx = c.bus_index()
    gens = [{"id": g.id, "bus": g.bus, "p_mw": float(p * res.base_mva), "q_mvar": float(q * res.base_mva),
             "q_min_mvar": g.q_min_mvar, "q_max_mvar": g.q_max_mvar,
             "at_q_limit": types[bidx[g.bus]] == "PQ (Q limit)"}
            for g, p, q in zip(c.generator, res.gen_p, res.gen_q)]
    # the power flow holds a bus's total Q within its generators' summed range (and shares it by rating); a
    # slack bus, or any bus with --no-q-limits, is not held: flagged where the bus total is outside
    by_bus: dict[int, list[dict]] = {}
    for x in gens:
        by_bus.setdefault(x["bus"], []).append(x)
    for group in by_bus.values():
        q = sum(x["q_mvar"] for x in group)
        lo = None if any(x["q_min_mvar"] is None for x in group) else sum(x["q_min_mvar"] for x in group)
        hi = None if any(x["q_max_mvar"] is None for x in group) else sum(x["q_max_mvar"] for x in group)
        outside = bool((lo is not None and q < lo - 1e-6) or (hi is not None and q > hi + 1e-6))
        for x in group:
            x["outside_q_range"] = outside
    farms = [{"id": f.id, "bus": f.bus, "wind_ms": f.wind_speed, "p_mw": float(farm_power[f.id].real * f.mva_base),
              "q_mvar": float(farm_power[f.id].imag * f.mva_base)} for f in c.wind_farm]
    for bus, group in by_bus.items():
        if group[0]["outside_q_range"]:
            why = "the slack bus holds its voltage regardless" if types[bidx[bus]] == "slack" else \
                "reactive limits ignored"
            names = ", ".join(x["id"] for x in group)
            _warn(f"bus {bus} ({names}): Q {sum(x['q_mvar'] for x in group):.1f} Mvar is outside the range of "
                  f"its generator(s) ({why})")
    if as_json:
        print(json.dumps({"buses": buses, "generators": gens, "wind_farms": farms, "iterations": res.iterations}))
        return
    from rich.table import Table
    limits = "" if q_limits else ", reactive limits ignored"
    t = Table(title=escape(f"power flow: {c.system.name} ({res.iterations} iterations{limits})"))
    for col in ("bus", "type", "V (pu)", "angle (deg)"):
        t.add_column(col, justify="right")
    for b in buses:
        t.add_row(str(b["bus"]), b["type"], f"{b['v_pu']:.4f}", f"{b['angle_deg']:.2f}")
    console.print(t)
    g = Table(title="generators")
    for col in ("id", "bus", "P (MW)", "Q (Mvar)", "Q range (Mvar)"):
        g.add_column(col, justify="right")
    for x in gens:
        lo, hi = x["q_min_mvar"], x["q_max_mvar"]
        span = "" if lo is None and hi is None else f"{'-inf' if lo is None else f'{lo:g}'} .. " \
                                                     f"{'inf' if hi is None else f'{hi:g}'}"
        g.add_row(escape(x["id"]), str(x["bus"]), f"{x['p_mw']:.1f}", f"{x['q_mvar']:.1f}",
                  span + (" [bold yellow]at limit[/]" if x["at_q_limit"] else "")
                  + (" [bold red]outside[/]" if x["outside_q_range"] else ""))
    console.print(g)
    if farms:
        w = Table(title="wind farms")
        for col in ("id", "bus", "wind (m/s)", "P (MW)", "Q (Mvar)"):
            w.add_column(col, justify="right")
        for x in farms:
            w.add_row(escape(x["id"]), str(x["bus"]), f"{x['wind_ms']:g}", f"{x['p_mw']:.1f}", f"{x['q_mvar']:.1f}")
        console.print(w)


UNSTABLE_REAL = 1e-4    # 1/s: a real part above this is a growing mode (time constant under 3 h; the rigid-body
#                         modes sit at 0 within 1e-7 on the bundled cases)


@app.command()
@_friendly
def eig(case: str = typer.Argument(..., help="bundled case name or case file"),
        variant: Optional[str] = typer.Option(None, help="variant(s), e.g. st1a-pss"),
        as_json: bool = typer.Option(False, "--json", help="print JSON only"),
        fmax: float = typer.Option(5.0, help="list oscillatory modes up to this frequency, Hz"),
        n_dominant: int = typer.Option(5, help="dominant states listed per mode")) -> None:
    """Eigenvalues of the linearised system: frequency, damping ratio, dominant states (participation)."""
    _positive("--fmax", fmax)
    if n_dominant < 1:
        raise UsageError(f"--n-dominant must be >= 1, got {n_dominant}")
    from wadc.analysis.linear import linearize
    from wadc.sim.system import build_system
    c = _load(case, variant)
    system = build_system(c)
    _announce_compile(system, entries=("dae_rhs",))
    lm = linearize(system)
    everything = lm.modes()
    # oscillatory: a complex pair that is not a numerically split real pair (the rigid-body zero modes)
    modes = [m for m in everything if m.frequency_hz >= 0.005 and m.damping_ratio < 0.999 and m.frequency_hz <= fmax]
    # an unstable mode is never left out: aperiodic ones (and any above --fmax) are listed apart
    unstable = [m for m in everything if m.eigenvalue.real > UNSTABLE_REAL and m not in modes]
    if as_json:
        print(json.dumps({"case": c.system.name, "variant": variant, "n_states": len(lm.states),
                          "modes": [m.to_dict(n_dominant) for m in modes],
                          "unstable_not_listed": [m.to_dict(n_dominant) for m in unstable]}))
        return
    from rich.table import Table
    t = Table(title=escape(f"oscillatory modes: {c.system.name}" + (f" [{variant}]" if variant else "")))
    for col in ("real", "imag", "f (Hz)", "zeta", "dominant states"):
        t.add_column(col, justify="right" if col != "dominant states" else "left")
    for m in modes:
        dom = ", ".join(f"{k} {v:.2f}" for k, v in m.dominant(n_dominant))
        zeta = f"{m.damping_ratio:.4f}" + (" [bold red]unstable[/]" if m.eigenvalue.real > UNSTABLE_REAL else "")
        t.add_row(f"{m.eigenvalue.real:.4f}", f"{m.eigenvalue.imag:.4f}", f"{m.frequency_hz:.3f}", zeta, escape(dom))
    console.print(t)
    for m in unstable:
        dom = ", ".join(f"{k} {v:.2f}" for k, v in m.dominant(n_dominant))
        kind = "aperiodic" if m.frequency_hz < 0.005 else f"{m.frequency_hz:.3f} Hz, above --fmax"
        _warn(f"unstable mode {m.eigenvalue.real:+.4f}{m.eigenvalue.imag:+.4f}j ({kind}): {dom}")


@app.command()
@_friendly
def simulate(case: str = typer.Argument(..., help="bundled case name or case file"),
             variant: Optional[str] = typer.Option(None, help="variant(s), e.g. st1a-pss"),
             scenario: Optional[str] = typer.Option(None, help="named scenario of the case"),
             t_end: Optional[float] = typer.Option(None, help="simulated time, s (default: the scenario's, else 10)"),
             step: Optional[float] = typer.Option(None, help="integration step, s (default 0.005)"),
             max_step: Optional[float] = typer.Option(
                 None, help="adaptive step: grow it by doublings up to this, s, where the trapezoidal rule's local "
                            "error allows (results at the step ends; events land exactly); default: fixed step"),
             out: Optional[Path] = typer.Option(None, help="save the time series (.parquet or .csv)"),
             force: bool = typer.Option(False, "--force", help="replace an existing --out file"),
             controller: Optional[str] = typer.Option(
                 None, help="wide-area controller on kundur-wind: " + ", ".join(CONTROLLERS)),
             weights: Optional[Path] = typer.Option(None, help="weights (.npz) for --controller wac / wac-no-wind "
                                                    "(wadc train's wac.npz, wac-no-wind.npz) or sb3 (sb3.npz)"),
             max_angle: float = typer.Option(180.0, help="loss-of-synchronism limit: rotor angle against the "
                                                         "centre of inertia, deg"),
             quiet: bool = typer.Option(False, help="no progress display"),
             as_json: bool = typer.Option(False, "--json", help="print a JSON summary on stdout (the run's "
                                          "counts, events, warnings, and with --controller its metrics and "
                                          "supervisor log); no progress display")) -> None:
    """Run a time-domain simulation and save its time series.

    Events of the scenario after --t-end are not applied and are listed as warnings."""
    _positive("--t-end", t_end)
    _positive("--step", step, upper=0.1)
    _positive("--max-step", max_step, upper=1.0)
    _positive("--max-angle", max_angle, upper=3600.0)
    if t_end is not None and step is not None and step > t_end:
        raise UsageError(f"--step {step:g} s is longer than --t-end {t_end:g} s")
    if max_step is not None and controller is not None:
        raise UsageError("--max-step is for runs without --controller (a controller steps the simulator on its PMU "
                         "frames at a fixed step)")
    if max_step is not None and max_step < (step if step is not None else 0.005):
        raise UsageError(f"--max-step {max_step:g} s is below the step ({step if step is not None else 0.005:g} s)")
    if weights is not None and controller not in WEIGHTED:
        raise UsageError(f"--weights is used only with --controller {', '.join(WEIGHTED)}")
    if out is not None:
        from wadc.io.output import check_file_target
        check_file_target(out, RESULT_SUFFIXES, force)
    if controller is not None:
        _simulate_controlled(case, variant, scenario, t_end, step, out, controller, weights, max_angle, as_json)
        return
    from wadc import _jit
    from wadc.sim.scenario import add_scenario, run_with_progress
    from wadc.sim.simulator import Simulator
    from wadc.sim.system import build_system
    try:
        c = _load(case, variant)
        system = build_system(c)
        if len(c.bus) <= QUICK_MAX_BUSES:
            _allow_quick_compile()
        _announce_compile(system)       # the case's kernels are chosen here, quick or not
    finally:
        _jit.allow_quick(None)
    step = step if step is not None else 0.005
    sim = Simulator(system, step=step, max_angle_deg=max_angle, max_step=max_step)
    horizon = 10.0
    if scenario is not None:
        horizon = add_scenario(sim, c, scenario).t_end
    horizon = t_end if t_end is not None else horizon
    if step > horizon:
        raise UsageError(f"--step {step:g} s is longer than the run ({horizon:g} s)")
    _check_record_size(system, horizon, step)
    options = {"case": case, "variant": variant, "scenario": scenario, "t_end": horizon, "step": step,
               "max_step": max_step, "max_angle": max_angle}
    inputs = [case] if Path(case).suffix else []
    try:
        if quiet or as_json or not sys.stderr.isatty():
            res = run_with_progress(sim, horizon)
        else:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
            with Progress(TextColumn("[bold]simulating"), BarColumn(), TextColumn("{task.completed:.2f}/{task.total:.2f} s"),
                          TimeElapsedColumn(), console=err_console._console(), transient=True) as prog:
                task = prog.add_task("sim", total=horizon)
                res = run_with_progress(sim, horizon, lambda t: prog.update(task, completed=t))
    except SimulationDiverged as exc:
        for w in sim.warnings:          # what the run noticed before it stopped (an island, a dead bus)
            _warn(w)
        kept = out is not None and exc.results is not None and len(exc.results) > 0
        if kept:
            _save_results(exc.results, out, options, inputs, stopped=str(exc).split(" (results")[0],
                          warnings=sim.warnings)
            err_console.plain(f"results up to t = {exc.results.t[-1]:.4f} s saved to {out}")
        if as_json:         # a script gets the summary of what ran on stdout; the message and exit 2 follow
            from wadc.io.output import finite_or_null
            print(json.dumps(finite_or_null(_run_summary(sim, case, variant, scenario, horizon, step,
                                                            out if kept else None, exc.results) | {
                "complete": False, "stopped": str(exc).split(" (results")[0], "t_stopped": exc.time})))
        raise
    sim.note_pending()
    pending = list(sim.warnings)        # events never applied, and islands formed (their machines unchecked)
    if out is not None:
        _save_results(res, out, options, inputs, warnings=pending)
    summary = _run_summary(sim, case, variant, scenario, horizon, step, out, res) | {"complete": True}
    if as_json:
        for w in pending:
            _warn(w)
        print(json.dumps(summary))
        return
    err_console.plain(f"simulated {horizon:g} s in {sim.stats['steps']} steps "
                      f"({sim.stats['iterations']} Newton iterations, {sim.stats['jacobians']} Jacobians)")
    for t, label in sim.log:
        err_console.plain(f"  t = {t:.4f} s: {label}")
    for w in pending:
        _warn(w)
    if out is not None:
        err_console.plain(f"saved {len(res)} rows x {len(res.columns())} columns to {out}")
    else:
        err_console.plain(NOT_SAVED)


def _run_summary(sim, case, variant, scenario, horizon, step, saved, res) -> dict:
    """``simulate --json``'s fields of a run, complete or stopped early (``res``: what it recorded)."""
    return {"case": case, "variant": variant, "scenario": scenario, "t_end": horizon, "step": step,
            "steps": sim.stats["steps"], "newton_iterations": sim.stats["iterations"],
            "jacobians": sim.stats["jacobians"], "events": _event_rows(sim.log), "warnings": list(sim.warnings),
            "saved": str(saved) if saved is not None else None, "rows": 0 if res is None else len(res),
            "columns": 0 if res is None else len(res.columns())}


def _event_rows(log) -> list[dict]:
    return [{"t": float(t), "event": label} for t, label in log]


def _save_results(res, out: Path, options: dict, inputs: list, stopped: str | None = None,
                  warnings: list[str] = ()) -> None:
    from wadc.io.output import write_file_with_manifest
    write_file_with_manifest(out, res.save, "simulate", options, inputs=inputs, stopped=stopped,
                             warnings=list(warnings))


def _check_cluster(workers: int | None, scheduler: str | None, serial: bool = False) -> None:
    """--workers / --scheduler (/ --serial) of the commands that run episodes on Dask."""
    if workers is not None and workers < 1:
        raise WadcError(f"--workers must be >= 1, got {workers}")
    if serial and (workers is not None or scheduler is not None):
        raise WadcError("--serial runs in this process: it does not take --workers or --scheduler")
    if workers is not None and scheduler is not None:
        raise WadcError("--workers starts a local cluster; with --scheduler the cluster's own workers are used")


def _cluster(workers: int | None, scheduler: str | None):
    """Where a training's episodes run: in this process unless --workers or --scheduler is given."""
    from wadc.studies.runner import Runner
    return Runner(n_workers=workers, scheduler=scheduler, serial=workers is None and scheduler is None)


@app.command()
@_friendly
def train(out: Path = typer.Option(Path("weights"), help="folder for wac.npz, wac-no-wind.npz, training.json"),
          seed: int = typer.Option(0, help="seed of disturbances, exploration and initial weights"),
          quick: bool = typer.Option(False, help="a reduced training budget (for smoke tests)"),
          force: bool = typer.Option(False, "--force", help="replace an existing --out folder"),
          sb3: bool = typer.Option(False, "--sb3", help="also train the Stable-Baselines3 baseline (sb3.npz; "
                                   "needs the 'rl' extra) on the same simulated seconds"),
          workers: Optional[int] = typer.Option(None, help="run the episodes on a local Dask cluster of this many "
                                                "worker processes (default: in this process)"),
          scheduler: Optional[str] = typer.Option(None, help="run the episodes on an existing Dask scheduler, "
                                                  "tcp://..."),
          teacher_gains: Optional[Tuple[float, float]] = typer.Option(None, "--teacher-gains", metavar="K_G K_P",
                                                                      help=TEACHER_GAINS_HELP)) -> None:
    """Pre-train the adaptive-critic controllers (with and without the wind channels) over randomised
    disturbances that exclude the paper's two test scenarios. The weights do not depend on --workers or
    --scheduler (every episode is a self-contained task)."""
    _seed(seed)
    from wadc.io.output import OutputFolder, check_dir_target
    from wadc.studies.reproduce import train_controllers
    _check_cluster(workers, scheduler)
    _check_teacher_gains(teacher_gains)
    check_dir_target(out, force)
    if sb3:
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            raise UsageError("--sb3 needs the 'rl' extra: pip install 'wadc[rl]' (CPU torch first)") from None
    budget = "quick" if quick else "full"
    _announce_compile(None)
    with OutputFolder(out, "train", {"out": out, "seed": seed, "budget": budget, "sb3": sb3, "workers": workers,
                                     "scheduler": scheduler, "teacher_gains": teacher_gains},
                      seed=seed, force=force) as tmp:
        with _status() as status, _cluster(workers, scheduler) as runner:
            train_controllers(tmp, seed=seed, budget=budget, progress=status, sb3=sb3, mapper=runner.map,
                              teacher_gains=teacher_gains)
    report = json.loads((out / "training.json").read_text())
    def num(v, fmt: str) -> str:        # NaN is written to JSON as null (no held-out episode completed)
        return "n/a" if v is None else format(v, fmt)
    for key, rep in report.items():
        err_console.print(f"{key}: held-out episode cost {num(rep['heldout_cost_init'], '.2f')} (init: {rep['init']}) "
                          f"-> {num(rep['heldout_cost_trained'], '.2f')} (trained); identifier RMSE "
                          f"{num(rep['identifier_rmse_heldout'], '.4f')} vs {num(rep['persistence_rmse_heldout'], '.4f')} "
                          f"persistence; {rep['wall_s']:.1f} s")
        if not rep.get("beats_init", True) or rep.get("kept_iteration") == 0:
            err_console.print(f"[yellow]warning[/]: {key} did not improve on its initialisation ({rep['init']}) on "
                              f"held-out disturbances: the weights written are the initial ones")
    err_console.print(f"weights written to {escape(str(out))}")


@app.command()
@_friendly
def reproduce(out: Path = typer.Option(Path("out/reproduce"), help="output folder"),
              weights: Optional[Path] = typer.Option(None, help="folder of trained weights (default: train now)"),
              seed: Optional[int] = typer.Option(None, help="training seed (default 0)"),
              quick: bool = typer.Option(False, help="reduced training budget (for smoke tests)"),
              force: bool = typer.Option(False, "--force", help="replace an existing --out folder"),
              teacher_gains: Optional[Tuple[float, float]] = typer.Option(
                  None, "--teacher-gains", metavar="K_G K_P", help=TEACHER_GAINS_HELP + " (when training here)"),
              workers: Optional[int] = typer.Option(None, help="train on a local Dask cluster of this many worker "
                                                    "processes (default: in this process; the weights are the same)"),
              scheduler: Optional[str] = typer.Option(None, help="train on an existing Dask scheduler, tcp://...")) -> None:
    """Reproduce the paper's case studies end to end: figures, metrics.json, time series and report.md."""
    _seed(seed)
    _check_teacher_gains(teacher_gains)
    _check_cluster(workers, scheduler)
    from wadc.io.output import check_dir_target
    check_dir_target(out, force)
    inputs = []
    if weights is not None:
        given = [name for name, value in (("--seed", seed is not None), ("--quick", quick),
                                          ("--teacher-gains", teacher_gains is not None),
                                          ("--workers", workers is not None), ("--scheduler", scheduler is not None))
                 if value]
        if given:
            one = len(given) == 1
            raise UsageError(f"{' and '.join(given)} {'sets' if one else 'set'} the training, which --weights skips; "
                             f"drop {'it' if one else 'them'} or --weights")
        if not weights.is_dir():
            raise UsageError(f"--weights '{weights}' must be a folder written by 'wadc train' "
                             f"(wac.npz, wac-no-wind.npz, training.json)")
        from wadc.studies.reproduce import load_controllers
        load_controllers(weights)          # identity and integrity checked before any work
        inputs = [weights]
        if out.resolve() == weights.resolve() or out.resolve() in weights.resolve().parents:
            if force:
                raise UsageError(f"--weights '{weights}' lies inside --out '{out}', which --force would replace")
    from wadc.io.output import OutputFolder
    from wadc.studies.reproduce import reproduce as run
    seed = 0 if seed is None else seed
    budget = "quick" if quick else "full"
    options = {"out": out, "weights": weights, "seed": seed, "budget": budget, "teacher_gains": teacher_gains,
               "workers": workers, "scheduler": scheduler}
    _announce_compile(None)
    with OutputFolder(out, "reproduce", options, seed=None if weights else seed, inputs=inputs, force=force) as tmp:
        with _status() as status, _cluster(workers, scheduler) as runner:
            summary = run(tmp, weights=weights, seed=seed, budget=budget, progress=status, teacher_gains=teacher_gains,
                          mapper=runner.map)
    from rich.table import Table
    t = Table(title="metrics (see report.md)")
    for col in ("case", "controller", "zeta", "f (Hz)", "settling (s)", "peak d31 (deg)", "IAE w31"):
        t.add_column(col)
    for case, per in summary["metrics"].items():
        for key, m in per.items():
            t.add_row(case, key, f"{m['damping_ratio']:.3f}", f"{m['frequency_hz']:.3f}",
                      f"{m['settling_time_s']:.2f}", f"{m['peak_delta31_deg']:.1f}", f"{m['iae_omega31']:.4f}")
    console.print(t)
    err_console.print(f"wrote {escape(str(out))}/report.md, metrics.json, figures/ and timeseries/ in "
                      f"{summary['wall_s']:.1f} s")


# ---- wadc evaluate (docs/evaluate.md) ----------------------------------------------------------------
@app.command()
@_friendly
def evaluate(out: Path = typer.Option(..., help="output folder: runs.parquet, runs.csv, summary.json, summary.md"),
             quick: bool = typer.Option(False, help="a reduced suite (for smoke tests)"),
             workers: Optional[int] = typer.Option(None, help="local Dask worker processes (default: all cores)"),
             scheduler: Optional[str] = typer.Option(None, help="address of an existing Dask scheduler, tcp://..."),
             serial: bool = typer.Option(False, help="run in this process, without Dask (debugging)"),
             controllers: Optional[str] = typer.Option(None, help="comma-separated keys (default: all registered)"),
             weights: Optional[Path] = typer.Option(None, help="folder of trained weights (DIR/wac.npz ...); "
                                                   "default: train the controllers that need them first"),
             seed: int = typer.Option(0, help="seed of the PMU realisations (and of training)"),
             latency_schedule: bool = typer.Option(True, help="wide-area gains scheduled on the frame age, "
                                                   "certified on the linear plant (docs/control.md)"),
             force: bool = typer.Option(False, "--force", help="replace an existing --out folder")) -> None:
    """The generalisation benchmark: every controller on disturbances none is trained on, crossed with
    latency, frame loss, jitter and noise."""
    from wadc.studies.evaluate import run_evaluation
    _seed(seed)
    _check_cluster(workers, scheduler, serial)
    if weights is not None and not weights.is_dir():
        raise WadcError(f"--weights {weights}: not a folder")
    keys = [k.strip() for k in controllers.split(",")] if controllers is not None else None
    _announce_compile(None)
    # one live display (rich allows one at a time): preparation messages, then the runs as they finish
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    with Progress(TextColumn("[bold]evaluate"), BarColumn(), TextColumn("{task.description}"),
                  TimeElapsedColumn(), console=err_console._console(), transient=True,
                  disable=not sys.stderr.isatty()) as prog:
        bar = prog.add_task("starting", total=None)
        lines = None if sys.stderr.isatty() else _LogLines()

        def note(msg):
            prog.update(bar, description=msg)
            if lines:
                lines(msg)

        def step(done, total, row):
            note(f"{done}/{total} simulations, last: {row['controller']} {row['scenario']}")
            prog.update(bar, completed=done, total=total)
        summary = run_evaluation(out, keys, quick=quick, workers=workers, scheduler=scheduler,
                                 weights_dir=weights, seed=seed, serial=serial, progress=step,
                                 note=note, force=force, schedule=latency_schedule)
    from rich.table import Table
    t = Table(title=f"evaluation headline ({summary['suite']['runs']} runs; see {out}/summary.md)")
    for col in ("controller", "runs", "better than PSS", "better than best baseline", "geomean IAE / best",
                "unstable"):
        t.add_column(col)
    for key, p in summary["controllers"].items():
        gm = p.get("geomean_iae_ratio_to_best_baseline")
        t.add_row(key, str(p["runs"]), str(p["better_than_pss"] if p["better_than_pss"] is not None else "n/a"),
                  f"{p['better_than_best_baseline']}/{p['compared_with_baselines']}"
                  if p["better_than_best_baseline"] is not None else "n/a",
                  "n/a" if gm is None else f"{gm:.3f}", str(p["unstable"]))
    console.print(t)
    for key, why in summary["skipped"].items():
        err_console.print(f"skipped {key}: {why}")
    err_console.print(f"wrote {out}/summary.md, summary.json, runs.parquet, runs.csv in "
                      f"{summary['suite']['wall_s']:.0f} s")
# ---- end of wadc evaluate ------------------------------------------------------------------------------


class _LogLines:
    """Progress for a log file (stderr not a terminal, e.g. nohup or CI): a time-stamped line when the phase
    changes (the message's first word) and otherwise at most one every ``every`` seconds."""

    def __init__(self, every: float = 15.0):
        self.t0 = time.monotonic()
        self.last = -math.inf
        self.phase = None
        self.every = every

    def __call__(self, message: str) -> None:
        now = time.monotonic()
        word = message.split(" ", 1)[0]
        phase = word if word.isalpha() else ""        # "12/1540 simulations ..." is one phase
        if phase != self.phase or now - self.last >= self.every:
            err_console.plain(f"[{now - self.t0:6.0f} s] {message}")
            self.last, self.phase = now, phase


class _status:
    """A rich status line for long runs; in a log (stderr not a terminal), :class:`_LogLines`."""

    def __enter__(self):
        self._live = err_console.status("starting") if sys.stderr.isatty() else None
        self._lines = None if self._live else _LogLines()
        if self._live:
            self._live.__enter__()
        return self

    def __call__(self, message: str) -> None:
        if self._live:
            self._live.update(escape(message))
        else:
            self._lines(message)

    def __exit__(self, *exc):
        if self._live:
            self._live.__exit__(*exc)
        return False


def _simulate_controlled(case, variant, scenario, t_end, step, out, controller, weights, max_angle,
                         as_json: bool = False) -> None:
    from wadc.studies.paper import STEP, STUDY_CASE, T_END
    if controller not in CONTROLLERS:
        raise UsageError(f"--controller '{controller}': unknown; one of {', '.join(CONTROLLERS)}")
    if case != STUDY_CASE:
        raise UsageError(f"--controller runs the paper's study system: use the case {STUDY_CASE}")
    if variant is not None:
        raise UsageError("--variant cannot be combined with --controller: the controller key selects the plant "
                         "(none = without PSS, the others with PSS)")
    if step is not None and not math.isclose(step, STEP):
        raise UsageError(f"--step cannot be changed with --controller: the study integrates at 1/240 s "
                         f"(four steps per PMU frame), got {step:g}")
    if max_angle != 180.0:
        raise UsageError("--max-angle is not used with --controller (the study keeps the default 180 deg)")
    if scenario is None:
        raise UsageError("--controller needs a --scenario (case1-vref or case2-fault)")
    if controller in WEIGHTED and weights is None:
        raise UsageError(f"--controller {controller} needs --weights (train them with: wadc train"
                         f"{' --sb3' if controller == 'sb3' else ''})")
    from wadc.case.loader import load_case
    from wadc.control.acd import AdaptiveCriticWAC
    from wadc.io.weights import case_fingerprint
    from wadc.sim.scenario import scenario_of
    from wadc.studies.paper import Study, acd_config
    scenario_of(load_case(STUDY_CASE), scenario)      # a bad name fails before anything is built
    ctrl = None
    if controller == "sb3":       # the policy file checked before the study systems are built
        from wadc.control.sb3_baseline import SB3Controller
        SB3Controller.load(weights)
    elif weights is not None:     # identity checked before the study systems are built
        expected = AdaptiveCriticWAC(acd_config(controller)[0]).active_channels
        ctrl = AdaptiveCriticWAC.load(weights, label=controller, channels=expected,
                                      fingerprint=case_fingerprint(load_case(STUDY_CASE)))
    from wadc.sim.events import disturbance_end
    from wadc.sim.scenario import to_events
    spec = scenario_of(load_case(STUDY_CASE), scenario)
    events = to_events(spec)
    end = disturbance_end(events, default=0.0)
    # the study's 10 s, unless the disturbance lasts longer: then the scenario's own length
    horizon = t_end if t_end is not None else (T_END if T_END >= end + 1.0 else spec.t_end)
    if events and horizon < end + 1.0:
        raise UsageError(f"--t-end {horizon:g} s: the metrics of '{scenario}' are measured from 0.5 s after its "
                         f"disturbance ends ({end:g} s); run to at least {end + 1.0:g} s")
    study = Study()
    _announce_compile(study.system, study.system_no_pss)
    _check_record_size(study.system, horizon, STEP)
    if ctrl is not None:
        study.weights[controller] = ctrl
    if controller == "sb3":
        study.baselines.load_sb3(weights)
    run = study.run(scenario, controller, t_end=horizon)
    for w in run.extra["warnings"]:      # events never applied, islands formed
        _warn(w)
    if out is not None:
        options = {"case": case, "scenario": scenario, "controller": controller, "t_end": horizon}
        _save_results(run.results, out, options, [weights] if weights else [], warnings=run.extra["warnings"])
    if as_json:
        from wadc.io.output import finite_or_null
        print(json.dumps({"case": case, "scenario": scenario, "controller": controller, "t_end": horizon,
                          "metrics": finite_or_null(run.metrics),
                          "events": _event_rows(run.results.events), "warnings": list(run.extra["warnings"]),
                          "supervisor": [{"t": float(t), "reason": r} for t, r in run.log.fallbacks],
                          "saved": str(out) if out is not None else None, "rows": len(run.results)}))
        return
    for t, label in run.results.events:
        err_console.plain(f"  t = {t:.4f} s: {label}")
    for k, v in run.metrics.items():
        err_console.print(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")
    for t, reason in run.log.fallbacks:
        err_console.print(f"  supervisor at t = {t:.3f} s: {escape(reason)}")
    if out is not None:
        err_console.print(f"saved {len(run.results)} rows to {escape(str(out))}")
    else:
        err_console.plain(NOT_SAVED)




@app.command("import-andes")
@_friendly
def import_andes(path: Path = typer.Argument(..., help="a case ANDES reads (xlsx, json, raw+dyr)"),
                 out: Path = typer.Option(..., help="wadc case file to write (.toml or .json)"),
                 dyr: Optional[Path] = typer.Option(None, help="PSS/E dyr file to go with a raw file"),
                 force: bool = typer.Option(False, "--force", help="replace an existing --out file"),
                 skip_unsupported: bool = typer.Option(
                     False, "--skip-unsupported",
                     help="leave out devices of models the importer cannot map (named in the case description)"),
                 andes_q_split: bool = typer.Option(
                     False, "--andes-q-split",
                     help="where several generators hold one bus, keep each one's Q from ANDES's own power flow "
                          "(the same operating point as ANDES, for side-by-side runs; default: shared by rating)")
                 ) -> None:
    """Convert a case through ANDES's own parser (needs the 'andes' extra)."""
    from wadc.io.output import check_file_target
    check_file_target(out, (".toml", ".json"), force)
    for name, p in (("case", path), ("--dyr", dyr)):
        if p is not None and not p.is_file():
            raise UsageError(f"{name} '{p}': no such file")
    if dyr is not None and path.suffix.lower() != ".raw":
        raise UsageError(f"--dyr goes with a PSS/E .raw file; '{path.name}' is a {path.suffix or 'suffixless'} case, "
                         f"which holds its dynamic data itself")
    from wadc.io.andes_import import import_andes as do_import, write_case
    from wadc.io.output import write_file_with_manifest
    raw = do_import(path, dyr=dyr, skip_unsupported=skip_unsupported, andes_q_split=andes_q_split)
    if "; left out: " in raw["system"]["description"]:
        _warn(raw["system"]["description"].split("; left out: ", 1)[1])
    write_file_with_manifest(out, lambda p: write_case(raw, p), "import-andes",
                             {"path": path, "dyr": dyr, "skip_unsupported": skip_unsupported,
                              "andes_q_split": andes_q_split},
                             inputs=[p for p in (path, dyr) if p is not None])
    err_console.print(f"wrote {escape(str(out))}: {len(raw['bus'])} buses, {len(raw['generator'])} generators")


# cases whose builds between them call every numba kernel of the simulator (each model, dense and sparse)
WARMUP_CASES = (("kundur-textbook", "st1a-pss+governors"), ("kundur-textbook", "dc1a"), ("kundur-wind", None),
                ("ieee39", None))


@app.command()
@_friendly
def warmup(aot: bool = typer.Option(True, "--aot/--no-aot", help="also compile them ahead of time (a C "
                                     "compiler is needed), so that later runs start without numba")) -> None:
    """Compile the simulator's numba kernels for every model once and cache them (the first run after an
    install or an upgrade; later runs load the cache in about a second), and the entry points ahead of time
    into an extension module (later runs need no numba at all: a fraction of a second)."""
    import time
    t0 = time.perf_counter()
    from wadc.sim import dae
    if dae.CACHE_REBUILT:
        err_console.print("the kernel sources changed since the kernels were cached: the stale cache was dropped")
    from wadc.sim.simulator import Simulator
    from wadc.sim.system import build_system
    err_console.print(f"preparing the simulator's numba kernels for every model: compiled once and cached in "
                      f"{escape(str(dae.CACHE_DIR))}; the first time this takes {COMPILE_TIME}, afterwards "
                      f"they load in about a second")
    with dae.complete_kernels():
        for name, variant in WARMUP_CASES:
            t1 = time.perf_counter()
            system = build_system(_load(name, variant))
            sim = Simulator(system, step=0.005)
            sim.advance(0.02)
            system.rhs(system.z0())          # the residual alone (linearisation, tests): an entry point too
            label = f"{name}" + (f" ({variant})" if variant else "")
            err_console.print(f"  {escape(label)}: {time.perf_counter() - t1:.1f} s")
    err_console.print(f"kernels ready in {time.perf_counter() - t0:.1f} s")
    import shutil
    from wadc.sim import kernel_cache
    # a first run's unoptimised kernels are never chosen again once the full-speed set is cached
    shutil.rmtree(kernel_cache.user_cache() / QUICK_FOLDER, ignore_errors=True)
    if aot:
        from wadc.sim import aot as ahead
        t1 = time.perf_counter()
        err_console.print(f"compiling them ahead of time for start-up without numba ({AOT_COMPILE_TIME}) into "
                          f"{escape(str(ahead.folder()))}")
        if ahead.build(log=lambda msg: err_console.print(escape(msg))) is not None:
            err_console.print(f"ahead-of-time kernels ready in {time.perf_counter() - t1:.1f} s")


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
