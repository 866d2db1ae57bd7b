"""The fair baselines of the adaptive critic, by key, built from one linearisation of the study's system.

    conv-wac-mc  the residue-designed lead-lag damper on all six channels (:func:`pod.design_multichannel_pod`)
    lqr          LQG: LQR on the modally reduced plant, Kalman observer on PMU speeds, latency predicted
                 (:func:`lqr.design_lqg`)
    sb3          a Stable-Baselines3 PPO policy trained on the Gymnasium environment (:mod:`sb3_baseline`;
                 optional extra ``rl``), loaded from weights set with :meth:`Baselines.load_sb3`

Every one of them drives the same six actuators as the adaptive critic (``G1..G4.exc.vaux``,
``WF.dp_wac``, ``WF.dq_wac``), sees only :class:`~wadc.measurements.pmu.WideAreaState` objects and runs
under the same supervisor (limits +-0.1 pu) in :func:`~wadc.control.loop.run_closed_loop`.
"""

from __future__ import annotations

from pathlib import Path

from wadc.control.pod import MultiChannelPOD, MultiChannelWAC, WideAreaLinearModel, design_multichannel_pod, \
    linearize_wide_area
from wadc.measurements.pmu import PMUConfig

BASELINES = ("conv-wac-mc", "lqr", "sb3")


class Baselines:
    """Designs (lazily, once) and hands out fresh baseline controllers for one system and PMU configuration."""

    def __init__(self, system, pmu: PMUConfig, target_damping: float = 0.25,
                 model: WideAreaLinearModel | None = None):
        self.system = system
        self.pmu = pmu
        self.target_damping = target_damping
        self._model = model             # the linearisation of ``system``, when the caller has it already
        self._pod: MultiChannelPOD | None = None
        self._lqg = None
        self._sb3 = None

    @property
    def model(self) -> WideAreaLinearModel:
        if self._model is None:
            self._model = linearize_wide_area(self.system)
        return self._model

    @property
    def pod(self) -> MultiChannelPOD:
        if self._pod is None:
            self._pod = design_multichannel_pod(model=self.model, target_damping=self.target_damping)
        return self._pod

    @property
    def lqg(self):
        if self._lqg is None:
            from wadc.control.lqr import design_lqg
            self._lqg = design_lqg(self.system, self.pmu, model=self.model)
        return self._lqg

    def load_sb3(self, path: str | Path) -> None:
        from wadc.control.sb3_baseline import SB3Controller
        self._sb3 = SB3Controller.load(path)

    def controller(self, key: str):
        if key == "conv-wac-mc":
            return MultiChannelWAC(self.pod, self.pmu.period)
        if key == "lqr":
            from wadc.control.lqr import LQGController
            return LQGController(self.lqg)
        if key == "sb3":
            if self._sb3 is None:
                raise KeyError("no SB3 policy loaded for 'sb3': train one with 'wadc train --sb3' (the 'rl' extra) "
                               "and pass its folder as --weights (in Python: Study.baselines.load_sb3(path))")
            return self._sb3.fresh()
        raise KeyError(f"unknown baseline '{key}'; one of {', '.join(BASELINES)}")
