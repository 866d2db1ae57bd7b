"""The ``wadc`` command line.

Every error a user can cause (a bad case, a diverging run, an unknown name) is printed as one clear
message and exits with status 2; tracebacks are for bugs.
"""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from wadc.errors import SimulationDiverged, WadcError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="wadc: wide-area damping control of wind-integrated power grids.")
err_console = Console(stderr=True)
console = Console()


def _friendly(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except WadcError as exc:          # SimulationDiverged included
            err_console.print(f"[bold red]error:[/] {exc}")
            raise typer.Exit(2) from None
        except KeyError as exc:
            err_console.print(f"[bold red]error:[/] {exc.args[0] if exc.args else exc}")
            raise typer.Exit(2) from None
    return wrapper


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
        console.print(f"[bold]{name}[/]: {c.system.description}")
        for v, spec in c.variants.items():
            console.print(f"  variant  [cyan]{v}[/]: {spec.description}")
        for s, spec in c.scenarios.items():
            console.print(f"  scenario [green]{s}[/]: {spec.description}")


@app.command()
@_friendly
def pf(case: str = typer.Argument(..., help="bundled case name or case file"),
       variant: Optional[str] = typer.Option(None, help="variant(s), e.g. st1a-pss or st1a-pss+governors"),
       as_json: bool = typer.Option(False, "--json", help="print JSON only")) -> None:
    """Solve the power flow and print bus voltages and generator outputs."""
    from wadc.network.powerflow import solve_power_flow
    c = _load(case, variant)
    res = solve_power_flow(c)
    buses = [{"bus": b, "v_pu": float(v), "angle_deg": float(a)} for b, v, a in zip(res.bus_ids, res.vm, res.va_deg)]
    gens = [{"id": g.id, "p_mw": float(p * res.base_mva), "q_mvar": float(q * res.base_mva)}
            for g, p, q in zip(c.generator, res.gen_p, res.gen_q)]
    if as_json:
        print(json.dumps({"buses": buses, "generators": gens, "iterations": res.iterations}))
        return
    t = Table(title=f"power flow: {c.system.name} ({res.iterations} iterations)")
    for col in ("bus", "V (pu)", "angle (deg)"):
        t.add_column(col, justify="right")
    for b in buses:
        t.add_row(str(b["bus"]), f"{b['v_pu']:.4f}", f"{b['angle_deg']:.2f}")
    console.print(t)
    g = Table(title="generators")
    for col in ("id", "P (MW)", "Q (Mvar)"):
        g.add_column(col, justify="right")
    for x in gens:
        g.add_row(x["id"], f"{x['p_mw']:.1f}", f"{x['q_mvar']:.1f}")
    console.print(g)


@app.command()
@_friendly
def eig(case: str = typer.Argument(..., help="bundled case name or case file"),
        variant: Optional[str] = typer.Option(None, help="variant(s), e.g. st1a-pss"),
        as_json: bool = typer.Option(False, "--json", help="print JSON only"),
        fmax: float = typer.Option(5.0, help="list oscillatory modes up to this frequency, Hz"),
        n_dominant: int = typer.Option(5, help="dominant states listed per mode")) -> None:
    """Eigenvalues of the linearised system: frequency, damping ratio, dominant states (participation)."""
    from wadc.analysis.linear import linearize
    from wadc.sim.system import build_system
    c = _load(case, variant)
    lm = linearize(build_system(c))
    # oscillatory: a complex pair that is not a numerically split real pair (the rigid-body zero modes)
    modes = [m for m in lm.modes() if m.frequency_hz >= 0.005 and m.damping_ratio < 0.999 and m.frequency_hz <= fmax]
    if as_json:
        print(json.dumps({"case": c.system.name, "variant": variant, "n_states": len(lm.states),
                          "modes": [m.to_dict(n_dominant) for m in modes]}))
        return
    t = Table(title=f"oscillatory modes: {c.system.name}" + (f" [{variant}]" if variant else ""))
    for col in ("real", "imag", "f (Hz)", "zeta", "dominant states"):
        t.add_column(col, justify="right" if col != "dominant states" else "left")
    for m in modes:
        dom = ", ".join(f"{k} {v:.2f}" for k, v in m.dominant(3))
        t.add_row(f"{m.eigenvalue.real:.4f}", f"{m.eigenvalue.imag:.4f}", f"{m.frequency_hz:.3f}",
                  f"{m.damping_ratio:.4f}", dom)
    console.print(t)


@app.command()
@_friendly
def simulate(case: str = typer.Argument(..., help="bundled case name or case file"),
             variant: Optional[str] = typer.Option(None, help="variant(s), e.g. st1a-pss"),
             scenario: Optional[str] = typer.Option(None, help="named scenario of the case"),
             t_end: Optional[float] = typer.Option(None, help="simulated time, s (default: the scenario's)"),
             step: float = typer.Option(0.005, help="integration step, s"),
             out: Optional[Path] = typer.Option(None, help="save the time series (.parquet or .csv)"),
             controller: Optional[str] = typer.Option(
                 None, help="wide-area controller on kundur-wind: none, pss, conv-wac, wac, wac-no-wind"),
             weights: Optional[Path] = typer.Option(None, help="weights (.npz) for --controller wac / wac-no-wind"),
             quiet: bool = typer.Option(False, help="no progress display")) -> None:
    """Run a time-domain simulation and save its time series."""
    if controller is not None:
        _simulate_controlled(case, scenario, t_end, out, controller, weights)
        return
    from wadc.sim.scenario import add_scenario, run_with_progress
    from wadc.sim.simulator import Simulator
    from wadc.sim.system import build_system
    c = _load(case, variant)
    system = build_system(c)
    sim = Simulator(system, step=step)
    horizon = 10.0
    if scenario:
        horizon = add_scenario(sim, c, scenario).t_end
    horizon = t_end if t_end is not None else horizon
    if not horizon > 0:
        raise WadcError(f"--t-end must be > 0 s, got {horizon}")
    try:
        if quiet or not sys.stderr.isatty():
            res = run_with_progress(sim, horizon)
        else:
            with Progress(TextColumn("[bold]simulating"), BarColumn(), TextColumn("{task.completed:.2f}/{task.total:.2f} s"),
                          TimeElapsedColumn(), console=err_console, transient=True) as prog:
                task = prog.add_task("sim", total=horizon)
                res = run_with_progress(sim, horizon, lambda t: prog.update(task, completed=t))
    except SimulationDiverged as exc:
        if out is not None and exc.results is not None and len(exc.results):
            exc.results.save(out)
            err_console.print(f"results up to t = {exc.results.t[-1]:.4f} s saved to {out}")
        raise
    err_console.print(f"simulated {horizon:g} s in {sim.stats['steps']} steps "
                      f"({sim.stats['iterations']} Newton iterations, {sim.stats['jacobians']} Jacobians)")
    for t, label in sim.log:
        err_console.print(f"  t = {t:.4f} s: {label}")
    if out is not None:
        res.save(out)
        err_console.print(f"saved {len(res)} rows x {res.to_pandas().shape[1]} columns to {out}")


@app.command()
@_friendly
def train(out: Path = typer.Option(Path("weights"), help="folder for wac.npz, wac-no-wind.npz, training.json"),
          seed: int = typer.Option(0, help="seed of disturbances, exploration and initial weights"),
          quick: bool = typer.Option(False, help="a reduced training budget (for smoke tests)")) -> None:
    """Pre-train the adaptive-critic controllers (with and without the wind channels) over randomised
    disturbances that exclude the paper's two test scenarios."""
    from wadc.studies.reproduce import train_controllers
    with _status() as status:
        train_controllers(out, seed=seed, budget="quick" if quick else "full", progress=status)
    report = json.loads((out / "training.json").read_text())
    for key, rep in report.items():
        err_console.print(f"{key}: held-out episode cost {rep['heldout_cost_init']:.2f} (init: {rep['init']}) -> "
                          f"{rep['heldout_cost_trained']:.2f} (trained); identifier RMSE {rep['identifier_rmse_heldout']:.4f} "
                          f"vs {rep['persistence_rmse_heldout']:.4f} persistence; {rep['wall_s']:.1f} s")
    err_console.print(f"weights written to {out}")


@app.command()
@_friendly
def reproduce(out: Path = typer.Option(Path("out/reproduce"), help="output folder"),
              weights: Optional[Path] = typer.Option(None, help="folder of trained weights (default: train now)"),
              seed: int = typer.Option(0, help="training seed"),
              quick: bool = typer.Option(False, help="reduced training budget (for smoke tests)")) -> None:
    """Reproduce the paper's case studies end to end: figures, metrics.json, time series and report.md."""
    from wadc.studies.reproduce import reproduce as run
    with _status() as status:
        summary = run(out, weights=weights, seed=seed, budget="quick" if quick else "full", progress=status)
    t = Table(title="metrics (see report.md)")
    for col in ("case", "controller", "zeta", "f (Hz)", "settling (s)", "peak d31 (deg)", "IAE w31"):
        t.add_column(col)
    for case, per in summary["metrics"].items():
        for key, m in per.items():
            t.add_row(case, key, f"{m['damping_ratio']:.3f}", f"{m['frequency_hz']:.3f}",
                      f"{m['settling_time_s']:.2f}", f"{m['peak_delta31_deg']:.1f}", f"{m['iae_omega31']:.4f}")
    console.print(t)
    err_console.print(f"wrote {out}/report.md, metrics.json, figures/ and timeseries/ in {summary['wall_s']:.1f} s")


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
             seed: int = typer.Option(0, help="seed of the PMU realisations (and of training)")) -> None:
    """The generalisation benchmark: every controller on disturbances none is trained on, crossed with
    latency, frame loss, jitter and noise."""
    from wadc.studies.evaluate import run_evaluation
    if workers is not None and workers < 1:
        raise WadcError(f"--workers must be >= 1, got {workers}")
    if serial and (workers is not None or scheduler is not None):
        raise WadcError("--serial runs in this process: it does not take --workers or --scheduler")
    if workers is not None and scheduler is not None:
        raise WadcError("--workers starts a local cluster; with --scheduler the cluster's own workers are used")
    if weights is not None and not weights.is_dir():
        raise WadcError(f"--weights {weights}: not a folder")
    keys = [k.strip() for k in controllers.split(",")] if controllers is not None else None
    # one live display (rich allows one at a time): preparation messages, then the runs as they finish
    with Progress(TextColumn("[bold]evaluate"), BarColumn(), TextColumn("{task.description}"),
                  TimeElapsedColumn(), console=err_console, transient=True,
                  disable=not sys.stderr.isatty()) as prog:
        bar = prog.add_task("starting", total=None)

        def step(done, total, row):
            prog.update(bar, completed=done, total=total,
                        description=f"{done}/{total} simulations, last: {row['controller']} {row['scenario']}")
        summary = run_evaluation(out, keys, quick=quick, workers=workers, scheduler=scheduler,
                                 weights_dir=weights, seed=seed, serial=serial, progress=step,
                                 note=lambda msg: prog.update(bar, description=msg))
    t = Table(title=f"evaluation headline ({summary['suite']['runs']} runs; see {out}/summary.md)")
    for col in ("controller", "runs", "better than PSS", "better than best baseline", "unstable"):
        t.add_column(col)
    for key, p in summary["controllers"].items():
        t.add_row(key, str(p["runs"]), str(p["better_than_pss"] if p["better_than_pss"] is not None else "n/a"),
                  f"{p['better_than_best_baseline']}/{p['compared_with_baselines']}"
                  if p["better_than_best_baseline"] is not None else "n/a", str(p["unstable"]))
    console.print(t)
    for key, why in summary["skipped"].items():
        err_console.print(f"skipped {key}: {why}")
    err_console.print(f"wrote {out}/summary.md, summary.json, runs.parquet, runs.csv in "
                      f"{summary['suite']['wall_s']:.0f} s")
# ---- end of wadc evaluate ------------------------------------------------------------------------------


class _status:
    """A rich status line for long runs (silent when stderr is not a terminal)."""

    def __enter__(self):
        self._live = err_console.status("starting") if sys.stderr.isatty() else None
        if self._live:
            self._live.__enter__()
        return self

    def __call__(self, message: str) -> None:
        if self._live:
            self._live.update(message)

    def __exit__(self, *exc):
        if self._live:
            self._live.__exit__(*exc)
        return False


def _simulate_controlled(case, scenario, t_end, out, controller, weights) -> None:
    from wadc.control.acd import AdaptiveCriticWAC
    from wadc.studies.paper import Study
    if case != "kundur-wind":
        raise WadcError("--controller runs the paper's study system: use the case kundur-wind")
    if scenario is None:
        raise WadcError("--controller needs a --scenario (case1-vref or case2-fault)")
    study = Study()
    if controller in ("wac", "wac-no-wind"):
        if weights is None:
            raise WadcError(f"--controller {controller} needs --weights (train them with: wadc train)")
        study.weights[controller] = AdaptiveCriticWAC.load(weights)
    run = study.run(scenario, controller, t_end=t_end or 10.0)
    for k, v in run.metrics.items():
        err_console.print(f"  {k}: {v:.4g}")
    for t, reason in run.log.fallbacks:
        err_console.print(f"  supervisor at t = {t:.3f} s: {reason}")
    if out is not None:
        run.results.save(out)
        err_console.print(f"saved {len(run.results)} rows to {out}")


@app.command("import-andes")
@_friendly
def import_andes(path: Path = typer.Argument(..., help="a case ANDES reads (xlsx, json, raw+dyr)"),
                 out: Path = typer.Option(..., help="wadc case file to write (.toml or .json)"),
                 dyr: Optional[Path] = typer.Option(None, help="PSS/E dyr file to go with a raw file")) -> None:
    """Convert a case through ANDES's own parser (needs the 'andes' extra)."""
    from wadc.io.andes_import import import_andes as do_import, write_case
    raw = do_import(path, dyr=dyr)
    write_case(raw, out)
    err_console.print(f"wrote {out}: {len(raw['bus'])} buses, {len(raw['generator'])} generators")


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
