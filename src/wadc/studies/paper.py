"""The paper's case studies (Section V, Figs. 6-9) on ``kundur-wind``, with their metrics.

Controllers, by key (the keys of metrics.json):

    none         no damping control: machines without PSS, no wide-area signal (variant no-pss)
    pss          local PSS on every machine, no wide-area signal
    conv-wac     PSS + the residue-designed lead-lag damper on the farm's P reference, input omega_1 - omega_3
    conv-wac-mc, lqr, sb3   PSS + the fair baselines on all six channels (control/baselines.py)
    wac          PSS + the adaptive-critic WAC on all six channels (exciters and the farm's P and Q),
                 warm-started from the teacher, critic-trained (HDP); online, its identifier and critic adapt,
                 its action step is off by default (control/acd.py: it made HDP worse, docs/control.md)
    wac-no-wind  PSS + the adaptive-critic WAC on the exciters only
    wac-frozen   the `wac` weights with online learning off (ablation)
    wac-dhp-frozen  the `wac-dhp` weights with online learning off (ablation: DHP learns online by default)
    wac-scratch  PSS + the adaptive critic trained from a random initialisation, no imitation (ablation;
                 with its own recipe at the full budget, :data:`ACD_RECIPES`)
    wac-dhp      PSS + the adaptive critic trained with DHP instead of HDP (ablation)
    wac-init     the `wac` weights as training initialised them (the warm start: the teacher imitated on the
                 state predicted to the present), before the critic iterations; learning online as `wac`
                 does (ablation: what the critic training adds)
    teacher      PSS + the energy-based proportional law on the received frame (ablation: no delay
                 compensation; the warm start imitates it on the predicted state, see `wac-init`)

Metrics, from the simulated trajectories (omega_31 = omega_1 - omega_3, delta_31 = delta_1 - delta_3):
damping ratio and frequency of the dominant inter-area oscillation of omega_31 from 0.5 s after the
disturbance, by two methods (``wadc.analysis.damping``: matrix pencil, and the log decrement of successive
extrema), with the method and whether they agree; 2 % settling time of delta_31 (inf when it has not
settled by the end of the run); peak delta_31 deviation, integral of |omega_31|, peak wide-area control
effort and peak DFIG rotor speed.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from wadc.analysis.damping import estimate_damping, settling_time
from wadc.analysis.metrics import iae as iae_of, net_transit
from wadc.analysis.energy import (EnergyEstimator, EnergyTrace, agreement, energy_from_measurements,
                                 energy_from_results)
from wadc.case.loader import load_case
from wadc.control.acd import ACDConfig, AdaptiveCriticWAC, TeacherLaw
from wadc.control.loop import EpisodeLog, NoWideArea, Supervisor, run_closed_loop
from wadc.control.baselines import BASELINES, Baselines
from wadc.control.pod import ConventionalWAC, PODDesign, design_pod
from wadc.control.training import BUDGETS, SystemCache
from wadc.measurements.pmu import PMUConfig, wide_area_measurements
from wadc.sim.events import disturbance_end as last_end
from wadc.sim.results import Results
from wadc.sim.scenario import add_scenario, to_events
from wadc.sim.simulator import Simulator
from wadc.sim.system import build_system

CASES = {
    "case1-vref": ("pss", "wac-no-wind", "wac"),
    "case2-fault": ("none", "pss", "conv-wac", "wac"),
}
METRIC_KEYS = ("damping_ratio", "damping_ratio_peaks", "damping_method", "damping_agree", "frequency_hz",
               "settling_time_s", "settled", "peak_delta31_deg", "iae_omega31", "net_omega31", "peak_control_pu",
               "peak_dfig_speed_pu", "damping_notes")
STEP = 1 / 240          # a quarter cycle: four steps per 60 frames/s PMU interval
T_END = 10.0
STUDY_CASE = "kundur-wind"


@dataclass
class Run:
    case: str
    controller: str
    results: Results
    log: EpisodeLog
    metrics: dict[str, float]
    J: np.ndarray | None = None           # critic's estimate over time (adaptive critic only)
    extra: dict = field(default_factory=dict)


def metrics_of(res: Results, log: EpisodeLog, disturbance_end: float) -> dict:
    t = res.t
    w31 = res["G1.omega"] - res["G3.omega"]
    d31 = np.rad2deg(res["G1.delta"] - res["G3.delta"])
    d0 = d31[0]
    est = estimate_damping(t, w31, t_start=disturbance_end + 0.5)
    # hold the band for at least one period of the swing (1 s when there is none)
    f = est.frequency_hz
    settling = settling_time(t, d31, disturbance_end, dwell=max(1.0, 1.0 / f) if f > 0 else 1.0)
    iae = iae_of(t, w31)
    # the net angle change over the window: the IAE's lower bound, reached when omega_31 never changes sign
    # (then the IAE cannot see the damping of a swing riding on the drift; analysis/metrics.py)
    net = net_transit(t, w31)
    peak_u = float(np.abs(log.u_applied).max()) if log.u_applied.size else 0.0
    speed = float(res["WF.omega_r"].max()) if "WF.omega_r" in res.system.state_names else math.nan
    return {"damping_ratio": est.zeta, "damping_ratio_peaks": est.zeta_peaks, "damping_method": est.method,
            "damping_agree": est.agree, "frequency_hz": est.frequency_hz, "settling_time_s": settling,
            "settled": math.isfinite(settling), "peak_delta31_deg": float(np.abs(d31 - d0).max()),
            "iae_omega31": iae, "net_omega31": net, "peak_control_pu": peak_u, "peak_dfig_speed_pu": speed,
            "damping_notes": list(est.notes)}


class Study:
    """Builds the systems once and runs the paper's cases with any of the controllers."""

    def __init__(self, pmu: PMUConfig | None = None, case_name: str = STUDY_CASE,
                 target_damping: float = 0.25):
        self.pmu = pmu or PMUConfig(rate=60.0, latency=0.05, seed=0)
        self.case_name = case_name
        self.case = load_case(case_name)
        self.case_no_pss = load_case(case_name, variant="no-pss")
        self.system = build_system(self.case)
        self.system_no_pss = build_system(self.case_no_pss)
        self.target_damping = target_damping
        self._pod: PODDesign | None = None
        self.weights: dict[str, AdaptiveCriticWAC] = {}
        self.baselines = Baselines(self.system, self.pmu, target_damping)   # designed on first use
        self._op_cache: SystemCache | None = None   # other operating points, built on first use

    @property
    def pod(self) -> PODDesign:
        if self._pod is None:
            self._pod = design_pod(self.system, actuator="WF.dp_wac", signal="G1.omega - G3.omega",
                                   target_damping=self.target_damping)
        return self._pod

    def teacher_law(self) -> TeacherLaw:
        """The teacher law the loaded critics were warm-started on (as pre-training applied their
        ``teacher_areas``, area signals needing two areas, ``teacher_local_age`` and the gains
        ``teacher_K_G``, ``teacher_K_P``), so that the `teacher` row is their initialisation; without loaded
        weights, the default's."""
        loaded = next((self.weights[k] for k in ACD_KEYS if self.weights.get(k) is not None), None)
        if loaded is None:
            return TeacherLaw.from_config(ACDConfig())
        return TeacherLaw.from_config(loaded.config, loaded.spec)

    def controller(self, key: str):
        """A fresh wide-area controller for a study key (``none``, ``pss``, ``conv-wac``, the baselines, the
        trained critics and their ablations); a trained one needs its weights in ``weights``."""
        if key in ("none", "pss"):
            return NoWideArea()
        if key == "conv-wac":
            return ConventionalWAC(self.pod, self.pmu.period)
        if key in BASELINES:
            return self.baselines.controller(key)
        if key == "teacher":
            # the law the critics imitated, here on the received frame: their warm start is `wac-init`
            return self.teacher_law()
        if key in ACD_KEYS or key in FROZEN or key in INIT:
            base = self.weights.get(FROZEN.get(key, key))
            if base is None:
                hint = (f" (the initial weights of '{INIT[key]}', {key}.npz, which current versions of wadc train "
                        f"write beside {INIT[key]}.npz)" if key in INIT else "")
                raise KeyError(f"no trained weights for '{key}'{hint}: train first (wadc train) or pass --weights")
            ctrl = copy.deepcopy(base)        # each run starts from the pre-trained weights, learns online
            ctrl.learning = key not in FROZEN
            return ctrl
        raise KeyError(f"unknown controller '{key}'; one of none, pss, conv-wac, {', '.join(BASELINES)}, teacher, "
                       f"{', '.join(FROZEN)}, {', '.join(INIT)}, "
                       f"{', '.join(ACD_KEYS)}")

    def system_for(self, key: str, operating_point: tuple[float, float] | None = None):
        """The system controller ``key`` runs on (no PSS for 'none'), at the case's or another operating point."""
        if operating_point is None:
            return self.system_no_pss if key == "none" else self.system
        if self._op_cache is None:
            self._op_cache = SystemCache(self.case_name)
        return self._op_cache.get(float(operating_point[0]), float(operating_point[1]),
                                  "no-pss" if key == "none" else None)

    def run(self, case: str, key: str, t_end: float = T_END,
            progress: Callable[[float], None] | None = None, *, pmu: PMUConfig | None = None,
            supervisor: Supervisor | None = None, events: list | None = None,
            operating_point: tuple[float, float] | None = None, disturbance_end: float | None = None) -> Run:
        """Run a case with controller ``key``. The paper's cases need only ``case`` (a scenario of the case).

        ``events`` (simulator events) replace the named scenario, ``case`` is then only a label;
        ``operating_point`` = (wind m/s, load scale) runs at that operating point instead of the case's
        (built as for pre-training, control/training.py); ``pmu`` and ``supervisor`` replace the study's
        defaults for this run; ``disturbance_end`` (s) overrides the end read from the events.
        """
        system = self.system_for(key, operating_point)
        sim = Simulator(system, step=STEP)
        if events is None:
            events = to_events(add_scenario(sim, system.case, case))
        else:
            sim.add(*events)
        ctrl = self.controller(key)
        meas = wide_area_measurements(system, pmu or self.pmu)
        log = run_closed_loop(sim, ctrl, t_end, measurements=meas, supervisor=supervisor, progress=progress)
        res = sim.results()
        if disturbance_end is None:
            disturbance_end = last_end(events)
        metrics = metrics_of(res, log, disturbance_end)
        J = np.array(ctrl.J_trace) if isinstance(ctrl, AdaptiveCriticWAC) and ctrl.J_trace else None
        not_applied = sim.note_pending()
        return Run(case, key, res, log, metrics, J, {"measurements": meas, "disturbance_end": disturbance_end,
                                                     "not_applied": not_applied, "warnings": list(sim.warnings)})

    def energy(self, run: Run) -> tuple[EnergyTrace, EnergyTrace]:
        """(actual, estimated) energy function of a run (Fig. 9c): the estimate from the PMU frames the
        controller received, at their measurement times (so latency shifts neither), with the default
        PMU placement and the pre-disturbance power flow as its reference."""
        log = run.log
        ts = log.timestamps
        new = np.isfinite(ts) & ~(ts <= np.concatenate([[-np.inf], ts[:-1]]))    # each frame once
        est = energy_from_measurements(ts[new], {c: v[new] for c, v in log.frames.items()},
                                       EnergyEstimator(run.results.system))
        return energy_from_results(run.results), est

    def energy_estimate(self, run: Run) -> dict[str, float]:
        """Estimated against actual energy after the disturbance (metrics.json ``energy_estimate``)."""
        actual, est = self.energy(run)
        return agreement(actual, est, run.extra["disturbance_end"])


ACD_KEYS = ("wac", "wac-no-wind", "wac-scratch", "wac-dhp")     # controllers with trained weights
FROZEN = {"wac-frozen": "wac", "wac-dhp-frozen": "wac-dhp"}     # ablations: these weights, online learning off
INIT = {"wac-init": "wac"}     # ablation: the initial weights of this trained critic (its own file, wac-init.npz)


# training recipes that differ from the budget's, at the full budget only (`wadc train`, `wadc reproduce`). From a
# random initialisation the policy has far to travel: the budget's 10 iterations of 30 actor steps, the step
# size halved after every rejected one, left it where it started (held-out cost 1.2096 -> 1.1940 on seed 0, local
# control alone 1.2100). With 30 iterations of 60 steps at 1e-3, no cut, a line search along each step and
# the rollout over 16 decisions (0.8 s, beyond the 0.55 s of training's latency) it goes 78-83 % of the way from local
# control alone to the teacher law on three seeds; chosen on seeds 1 and 2 among three recipes by a rule
# fixed before they ran (docs/critic-experiments.md, "Session 16")
ACD_RECIPES = {"wac-scratch": dict(n_iter=30, actor_steps=60, actor_lr=1e-3, reject_lr_factor=1.0,
                                   step_scales=(0.25, 0.5, 1.0, 2.0), horizon=16)}


def acd_training(key: str, budget: str = "full") -> dict:
    """The keyword arguments of :func:`wadc.control.training.train` for this critic at this budget
    (:data:`~wadc.control.training.BUDGETS`, with the key's :data:`ACD_RECIPES` at the full budget)."""
    if key not in ACD_KEYS:
        raise KeyError(f"no adaptive-critic configuration for '{key}'; one of {', '.join(ACD_KEYS)}")
    if budget not in BUDGETS:
        raise KeyError(f"no training budget '{budget}'; one of {', '.join(BUDGETS)}")
    return {**BUDGETS[budget], **(ACD_RECIPES.get(key, {}) if budget == "full" else {})}


def acd_config(key: str, seed: int = 0, teacher_gains: tuple[float, float] | None = None) -> tuple[ACDConfig, str]:
    """Configuration and initialisation ("teacher" or "scratch") of each trained adaptive critic.
    ``teacher_gains``: (K_G, K_P) of the warm start's teacher law instead of ACDConfig's defaults."""
    if key not in ACD_KEYS:
        raise KeyError(f"no adaptive-critic configuration for '{key}'; one of {', '.join(ACD_KEYS)}")
    gains = {} if teacher_gains is None else dict(zip(("teacher_K_G", "teacher_K_P"), map(float, teacher_gains)))
    cfg = ACDConfig(wind=(key != "wac-no-wind"), mode="dhp" if key == "wac-dhp" else "hdp", seed=seed, **gains)
    return cfg, "scratch" if key == "wac-scratch" else "teacher"
