"""``wadc reproduce``: train (or load) the controllers, run the paper's cases, write figures, metrics, the
time series and a report.

    DIR/figures/fig6_case1.png ... fig9_control.png
    DIR/metrics.json            {"case1-vref": {"pss": {...}, ...}, "case2-fault": {...}}
    DIR/timeseries/<case>__<controller>.parquet
    DIR/weights/wac.npz, wac-no-wind.npz, wac-init.npz (wac's initial weights), training.json
    DIR/report.md
"""

from __future__ import annotations

import json
import math
import shutil
import time
import uuid
from pathlib import Path
from typing import Callable

import numpy as np

from wadc.analysis.damping import ATOL, RTOL
from wadc.case.loader import load_case
from wadc.control.acd import AdaptiveCriticWAC
from wadc.errors import WeightsError
from wadc.io.output import write_json
from wadc.io.weights import case_fingerprint
from wadc.control.training import BUDGETS, SystemCache, train
from wadc.sim.results import atomic_write
from wadc.studies.paper import ACD_KEYS, CASES, INIT, METRIC_KEYS, STUDY_CASE, Run, Study, acd_config, acd_training

LABELS = {"none": "No control", "pss": "PSS", "conv-wac": "Conv. WAC", "wac": "Prop. WAC (with wind)",
          "wac-no-wind": "Prop. WAC (no wind)"}
TRAINING = BUDGETS
TRAINED = {"full": ACD_KEYS, "quick": ("wac", "wac-no-wind")}


def train_controllers(out: Path, seed: int = 0, budget: str = "full",
                      progress: Callable[[str], None] | None = None, sb3: bool = False,
                      mapper: Callable | None = None,
                      teacher_gains: tuple[float, float] | None = None) -> dict[str, AdaptiveCriticWAC]:
    """Pre-train the adaptive critics (the quick budget only `wac` and `wac-no-wind`); save the weights, the
    training report ``training.json`` and the training curves ``training_curves.png``. With ``sb3`` also the
    Stable-Baselines3 baseline (``sb3.npz``, report ``sb3_training.json``) on the same simulated seconds.
    ``mapper``: where the episodes run (:func:`wadc.control.training.train`; e.g. ``Runner.map``).
    ``teacher_gains``: (K_G, K_P) of the warm start's teacher law (default: ACDConfig's); they travel with
    the weights."""
    note = progress or (lambda msg: None)
    cache = SystemCache()
    ctrls, reports = {}, {}
    run_id = uuid.uuid4().hex          # ties the two weights files and training.json of one training run
    fingerprint = case_fingerprint(load_case(STUDY_CASE))
    for key in TRAINED[budget]:
        t0 = time.perf_counter()
        config, init = acd_config(key, seed, teacher_gains)
        recipe = acd_training(key, budget)
        ctrl, rep = train(config, init=init, seed=seed, cache=cache,
                          progress=lambda stage, k, n, key=key: note(f"training {key}: {stage} {k}/{n}"),
                          mapper=mapper, **recipe)
        meta = {"seed": seed, "budget": budget, "run_id": run_id}
        ctrl.save(out / f"{key}.npz", meta=meta, label=key, fingerprint=fingerprint)
        ctrls[key] = ctrl
        reports[key] = {**rep.as_dict(), "wall_s": time.perf_counter() - t0, "run_id": run_id,
                        "recipe": {k: list(v) if isinstance(v, tuple) else v for k, v in recipe.items()},
                        "beats_init": bool(rep.heldout_cost_trained < rep.heldout_cost_init)}
        for init_key, base in INIT.items():
            if base == key:       # the initial weights, so that the critic training is judged against them
                rep.initial.save(out / f"{init_key}.npz", meta={**meta, "initial_of": key}, label=init_key,
                                 fingerprint=fingerprint)
                ctrls[init_key] = rep.initial
                reports[key]["initial_weights"] = f"{init_key}.npz"
    write_json(out / "training.json", reports)
    training_figure(reports, out / "training_curves.png")
    if sb3:
        train_sb3_baseline(out, seed, budget, note)
    return ctrls


def train_sb3_baseline(out: Path, seed: int, budget: str, note: Callable[[str], None]) -> Path:
    """The SB3 baseline with the adaptive critic's pre-training budget in simulated seconds (``rl`` extra)."""
    from wadc.control.sb3_baseline import train_sb3
    from wadc.control.training import pretraining_simulated_seconds
    seconds = pretraining_simulated_seconds(**TRAINING[budget])
    t0 = time.perf_counter()
    train_sb3(out / "sb3.npz", seed=seed, simulated_seconds=seconds,
              progress=lambda done, total: note(f"training sb3: {done:.0f}/{total:.0f} simulated s"))
    report = {"algorithm": "ppo", "simulated_s": seconds, "budget": budget, "seed": seed,
              "wall_s": time.perf_counter() - t0}
    write_json(out / "sb3_training.json", report)
    return out / "sb3.npz"


def training_figure(reports: dict[str, dict], path: Path) -> Path:
    """Held-out cost against training episodes, one line per controller (the initial weights at 0)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4))
    for key, rep in reports.items():
        ep = [p["episodes"] for p in rep["curve"]]
        ax.plot(ep, [p["heldout_cost"] for p in rep["curve"]], marker="o", ms=3,
                label=f"{key} (init: {rep['init']}, {rep['mode'].upper()})")
        if math.isfinite(rep.get("heldout_cost_teacher", math.nan)) and key == "wac":
            ax.axhline(rep["heldout_cost_teacher"], color="k", ls=":", lw=0.8, label="teacher law")
            ax.axhline(rep["heldout_cost_none"], color="k", ls="--", lw=0.8, label="PSS alone")
    ax.set_xlabel("training episodes (critic iterations)")
    ax.set_ylabel("mean held-out episode cost")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Adaptive-critic training: held-out cost (learning off, 50 ms latency)")
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png", bbox_inches="tight"))
    plt.close(fig)
    return path


def load_controllers(folder: Path, keys: tuple[str, ...] = ACD_KEYS,
                     required: tuple[str, ...] = ("wac", "wac-no-wind")) -> dict[str, AdaptiveCriticWAC]:
    """The trained adaptive critics of one training run in the folder: every key of ``required`` and those
    of ``keys`` that have a file, each checked against its key, channels and the study system."""
    fingerprint = case_fingerprint(load_case(STUDY_CASE))
    ctrls = {}
    for key in dict.fromkeys((*required, *keys)):
        if key in required or (folder / f"{key}.npz").exists():
            expected = AdaptiveCriticWAC(acd_config(INIT.get(key, key))[0]).active_channels
            ctrls[key] = AdaptiveCriticWAC.load(folder / f"{key}.npz", label=key, fingerprint=fingerprint,
                                                channels=expected)
    runs = {key: c.meta.get("run_id") for key, c in ctrls.items()}
    if len(set(runs.values())) > 1:
        raise WeightsError(f"{folder}: the weights files come from different training runs {runs}; "
                           f"retrain them together with: wadc train")
    return ctrls


def _tie(res) -> np.ndarray:
    df = res.to_pandas()
    return (df["L7-8a.p_mw"] + df["L7-8b.p_mw"]).to_numpy()


def _figures(runs: dict[tuple[str, str], Run], study: Study, out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out.mkdir(parents=True, exist_ok=True)
    written = []

    def save(fig, name):
        path = out / name
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png", bbox_inches="tight"))
        plt.close(fig)
        written.append(name)

    def w31(r):
        return r.results["G1.omega"] - r.results["G3.omega"]

    def d31(r):
        return np.rad2deg(r.results["G1.delta"] - r.results["G3.delta"])

    # Fig. 6: case 1
    keys = CASES["case1-vref"]
    fig, ax = plt.subplots(5, 1, figsize=(7, 11), sharex=True)
    for k in keys:
        r = runs[("case1-vref", k)]
        t = r.results.t
        ax[0].plot(t, w31(r), label=LABELS[k])
        ax[1].plot(t, d31(r), label=LABELS[k])
        ax[2].plot(t, _tie(r.results), label=LABELS[k])
        ax[3].plot(t, r.results["WF.P"] * 210, label=LABELS[k])
        ax[4].plot(t, r.results["WF.Q"] * 210, label=LABELS[k])
    for a, lab in zip(ax, ("$\\omega_{31}$ (pu)", "$\\delta_{31}$ (degree)", "$P_{Tie-line}$ (MW)",
                           "$P_{Wind G.}$ (MW)", "$Q_{Wind G.}$ (MVar)")):
        a.set_ylabel(lab)
        a.grid(alpha=0.3)
        a.legend(fontsize=7, loc="upper right")
    ax[-1].set_xlabel("t (s)")
    fig.suptitle("Fig. 6: case 1, G2 Vref 1.0 -> 1.3 pu for 300 ms")
    save(fig, "fig6_case1.png")

    # Fig. 7: wind generator under the proposed WAC (case 1)
    r = runs[("case1-vref", "wac")]
    t = r.results.t
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].plot(t, r.results["WF.omega_r"], label="Rotor speed")
    ax[0].plot(t, r.results["WF.omega_t"], label="Turbine speed")
    ax[0].set_ylabel("Speed (pu)")
    ax[0].legend(fontsize=8)
    ax[1].plot(t, r.results["WF.Pm"])
    ax[1].set_ylabel("$P_m$ (pu)")
    for a in ax:
        a.ticklabel_format(axis="y", useOffset=False)
    ax[1].set_xlabel("t (s)")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle("Fig. 7: wind generator response with the proposed WAC (case 1)")
    save(fig, "fig7_wind.png")

    # Fig. 8: case 2
    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for k in CASES["case2-fault"]:
        r = runs[("case2-fault", k)]
        ax[0].plot(r.results.t, w31(r), label=LABELS[k])
        ax[1].plot(r.results.t, d31(r), label=LABELS[k])
    ax[0].set_ylabel("$\\omega_{31}$ (pu)")
    ax[1].set_ylabel("$\\delta_{31}$ (deg.)")
    ax[1].set_xlabel("t (s)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle("Fig. 8: case 2, 300 ms fault at bus 13")
    save(fig, "fig8_case2.png")

    # Fig. 9: control signals and energy function (case 2, proposed WAC)
    r = runs[("case2-fault", "wac")]
    res, log = r.results, r.log
    t = res.t
    fig, ax = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for g in ("G1", "G2", "G3", "G4"):
        ax[0].plot(t, res[f"{g}.pss.vss"], lw=0.8, label=f"{g} PSS ($\\Delta V_t$)")
    # the farm's control as it reaches the grid: its voltage-support reference asks for up to 1.7 pu
    # during the fault, the current-limited converter delivers about half of that (farm base); what it
    # delivers includes the wide-area share of panel (b)
    ax[0].plot(t, res["WF.P"] - res["WF.P"][0], "k--", label="Wind $\\Delta P$ delivered (local + WAC)")
    ax[0].plot(t, res["WF.Q"] - res["WF.Q"][0], "k:", label="Wind $\\Delta Q$ delivered (local + WAC)")
    ax[0].set_ylabel("$u_{loc}$ (pu)")
    for j, c in enumerate(log.channels):
        ax[1].step(log.t, log.u_applied[:, j], where="post", lw=0.8, label=c)
    ax[1].set_ylabel("$u_{wac}$ (pu)")
    actual, est = study.energy(r)
    # both as they are, on one axis: the estimate's own zero is the operator's pre-disturbance power flow
    ax[2].plot(actual.t, actual.total, label="Actual $V$ (simulator state)")
    ax[2].plot(est.t, est.total, "--", label="Estimated $V$ (PMU frames)")
    after = actual.t > r.extra["disturbance_end"]
    top = 1.3 * max(np.abs(actual.total[after]).max(), np.abs(est.total[est.t > r.extra["disturbance_end"]]).max())
    ax[2].set_ylim(-0.3 * top, top)          # the fault-on values run off the scale
    ax[2].set_ylabel("V (pu s)")
    if r.J is not None and len(r.J):
        axj = ax[2].twinx()
        axj.plot(r.J[:, 0], r.J[:, 1], color="0.6", lw=0.8, label="Critic J (right axis)")
        axj.set_ylabel("critic J")
        axj.legend(fontsize=7, loc="lower right")
    ax[2].set_xlabel("t (s)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7, loc="upper right")
    fig.suptitle("Fig. 9: local and wide-area control and the energy function (case 2, proposed WAC)")
    save(fig, "fig9_control.png")
    return written


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    if isinstance(v, str):
        return v
    if isinstance(v, float) and math.isinf(v):
        return "not settled"
    return f"{v:.4g}"


def reproduce(out: str | Path, weights: str | Path | None = None, seed: int = 0, budget: str = "full",
              progress: Callable[[str], None] | None = None, evaluation: str | Path | None = None,
              teacher_gains: tuple[float, float] | None = None, mapper: Callable | None = None) -> dict:
    """The paper's cases end to end into ``out``; without ``weights`` the critics are trained first
    (:func:`train_controllers`, its episodes on ``mapper``, e.g. ``Runner.map``: the weights do not depend on it)."""
    out = Path(out)
    note = progress or (lambda msg: None)
    t0 = time.perf_counter()
    study = Study()
    if weights is not None:
        ctrls = load_controllers(Path(weights))
        trained_here = False
    else:
        ctrls = train_controllers(out / "weights", seed=seed, budget=budget, progress=note,
                                  teacher_gains=teacher_gains, mapper=mapper)
        trained_here = True
    t_train = time.perf_counter() - t0
    study.weights.update(ctrls)
    note("designing the conventional WAC")
    pod_text = study.pod.describe()
    runs: dict[tuple[str, str], Run] = {}
    metrics: dict[str, dict[str, dict[str, float]]] = {}
    per_frame = []
    for case, keys in CASES.items():
        metrics[case] = {}
        for key in keys:
            note(f"running {case} / {key}")
            t1 = time.perf_counter()
            r = study.run(case, key)
            if key.startswith("wac"):
                per_frame.append((time.perf_counter() - t1) / max(1, len(r.log.t)))
            runs[(case, key)] = r
            metrics[case][key] = {k: r.metrics[k] for k in METRIC_KEYS}
            if (case, key) == ("case2-fault", "wac"):
                metrics[case][key]["energy_estimate"] = study.energy_estimate(r)
            path = out / "timeseries" / f"{case}__{key}.parquet"
            r.results.save(path)
    note("writing figures and report")
    figs = _figures(runs, study, out / "figures")
    write_json(out / "metrics.json", metrics)
    training = training_report(out, weights, ctrls)
    curves = None
    if training:
        curves = "weights/training_curves.png"
        if weights is not None:       # the loaded folder's figure, copied: the report links inside OUT only
            source = Path(weights) / "training_curves.png"
            curves = f"figures/{source.name}" if source.exists() else None
            if curves:
                shutil.copyfile(source, out / curves)
    provenance = "trained in this run" if trained_here else _provenance(Path(weights), ctrls)
    report = _report(metrics, figs, pod_text, training, study, provenance, t_train,
                     time.perf_counter() - t0, curves)
    report += _evaluation_link(out, Path(evaluation) if evaluation is not None else out.parent / "evaluate")
    atomic_write(out / "report.md", lambda tmp: Path(tmp).write_text(report))
    return {"metrics": metrics, "figures": figs, "wall_s": time.perf_counter() - t0, "train_s": t_train}


def _provenance(folder: Path, ctrls: dict[str, AdaptiveCriticWAC]) -> str:
    """Where loaded weights come from: the folder, and the training's budget, seed and run id."""
    meta = next(iter(ctrls.values())).meta if ctrls else {}
    about = ", ".join(f"{k} {meta[k]}" for k in ("budget", "seed", "run_id") if meta.get(k) is not None)
    return f"loaded from {folder}" + (f" ({about})" if about else "")


def training_report(out: Path, weights: str | Path | None, ctrls: dict[str, AdaptiveCriticWAC]) -> dict:
    """The training report of the weights used: X's own training.json with --weights X, never OUT's."""
    source = Path(weights) if weights is not None else Path(out) / "weights"
    if not (source / "training.json").exists():
        return {}
    training = json.loads((source / "training.json").read_text())
    run_id = next(iter(ctrls.values())).meta.get("run_id") if weights is not None else None
    if run_id is not None and any(rep.get("run_id") != run_id for rep in training.values()):
        raise WeightsError(f"{source / 'training.json'} belongs to another training run than its weights")
    return training


def _evaluation_link(out: Path, folder: Path) -> str:
    """A section pointing at the generalisation benchmark (wadc evaluate) when its summary exists."""
    summary = folder / "summary.json"
    if not summary.exists():
        return ""
    import os
    s = json.loads(summary.read_text())
    rel = os.path.relpath(folder / "summary.md", out)
    lines = ["## Generalisation benchmark", "",
             f"Beyond the paper's two cases: [{rel}]({rel}) ({s['suite']['runs']} runs on held-out disturbances "
             "and communication conditions). Runs better than PSS alone / than the best other baseline, and the "
             "geometric mean of the IAE over the best other baseline's:", ""]
    for key, p in s["controllers"].items():
        gm = p.get("geomean_iae_ratio_to_best_baseline")
        lines.append(f"- `{key}`: {p['better_than_pss'] if p['better_than_pss'] is not None else 'n/a'} / "
                     f"{p['better_than_best_baseline'] if p['better_than_best_baseline'] is not None else 'n/a'} "
                     f"of {p['runs']}, geomean {'n/a' if gm is None else f'{gm:.3f}'}, {p['unstable']} unstable")
    return "\n".join(lines + ["", s["definition"], ""])


def _report(metrics, figs, pod_text, training, study: Study, provenance: str, t_train: float, wall: float,
            curves: str | None = None) -> str:
    lines = ["# wadc reproduction: Yousefian, Bhattarai & Kamalasadan, wide-area damping with a DFIG farm", ""]
    lines += [f"System: `{study.case_name}` (docs/wind.md). PMU: {study.pmu.rate:g} frames/s, latency "
              f"{study.pmu.latency * 1e3:g} ms, jitter {study.pmu.jitter * 1e3:g} ms, loss {study.pmu.loss:g}. "
              f"Integration step 1/240 s. Wide-area outputs limited to +-0.1 pu by the supervisor.", ""]
    lines += ["## Metrics", "",
              "Damping ratio and frequency of the 0.2-0.9 Hz swing of omega_31 from 0.5 s after the disturbance, "
              "by two methods (`wadc.analysis.damping`): `damping_ratio` by the method named in `damping_method` "
              "(matrix pencil, modes ranked by energy in the window), `damping_ratio_peaks` by the log decrement "
              "of successive extrema; `damping_agree` says whether they agree within "
              f"{ATOL:g} + {RTOL:g} max|zeta| (a **no** means read both; notes in metrics.json). Settling: 2 % band of "
              "delta_31 around its final mean, \"not settled\" when it is still outside the band at the end; "
              "IAE: integral of |omega_31| (pu s); control effort: peak applied u_wac.", ""]
    cols = [k for k in METRIC_KEYS if k != "damping_notes"]
    head = "| case | controller | " + " | ".join(cols) + " |"
    lines += [head, "|" + "---|" * (len(cols) + 2)]
    for case, per in metrics.items():
        for key, m in per.items():
            lines.append(f"| {case} | {LABELS[key]} | " + " | ".join(_fmt(m[k]) for k in cols) + " |")
    lines += ["", "Whichever controller comes out ahead, these are the numbers this run measured.", ""]
    lines += ["## Figures", ""] + [f"![{f}](figures/{f})" for f in figs] + [""]
    lines += ["## Conventional WAC design", "", "```", pod_text, "```", ""]
    lines += ["## Adaptive critic training", ""]
    lines.append(f"Weights {provenance}; training wall time {t_train:.1f} s; total run {wall:.1f} s.")
    for key, rep in training.items():
        change = (rep["heldout_cost_trained"] / rep["heldout_cost_init"] - 1) * 100
        lines += ["", f"- `{key}` (init: {rep['init']}, {rep['mode'].upper()}): identifier held-out RMSE "
                  f"{rep['identifier_rmse_heldout']:.4f} (persistence {rep['persistence_rmse_heldout']:.4f}); mean "
                  f"held-out episode cost: PSS alone {rep['heldout_cost_none']:.2f}, teacher law "
                  f"{rep['heldout_cost_teacher']:.2f}, initial weights {rep['heldout_cost_init']:.2f}, "
                  f"critic-trained {rep['heldout_cost_trained']:.2f} ({change:+.1f} % against its initialisation"
                  f"{'' if rep['heldout_cost_trained'] < rep['heldout_cost_init'] else ': training did NOT beat it'}); "
                  + (f"per episode over PSS alone's: initial {rep['heldout_ratio_init']:.3f}, critic-trained "
                     f"{rep['heldout_ratio_trained']:.3f}; "
                     if rep.get("heldout_ratio_init") is not None and rep.get("heldout_ratio_trained") is not None
                     else "") +
                  f"{rep['episodes']} training episodes, weights kept from iteration {rep['kept_iteration']}, "
                  f"{len(rep.get('skipped', []))} skipped (lost stability)."]
    if curves:
        lines += ["", f"![training curves]({curves})"]
    lines.append("")
    return "\n".join(lines)
