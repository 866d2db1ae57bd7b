"""Two-level control in the loop (the paper's eq. 14): u = u_loc + u_wac (+ set points).

The local level lives in the plant models (PSS and AVR at each exciter's summing junction, MPPT/droop and
voltage support in the wind farm). The wide-area level adds ``u_wac`` on the auxiliary inputs of the
actuators: each exciter's ``vaux`` (dVt_wac) and the farm's ``dp_wac`` / ``dq_wac``. At every PMU
reporting instant the loop measures, hands the controller the newest wide-area state that has arrived,
passes its answer through the :class:`Supervisor` and sets the actuators.

A controller is any object with ``channels`` (actuator input names), ``reset()`` and
``act(state) -> array`` (one value per channel); it sees only :class:`WideAreaState` objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from wadc.measurements.pmu import PMUConfig, WideAreaMeasurements, WideAreaState, wide_area_measurements
from wadc.sim.simulator import Simulator


class Controller(Protocol):
    channels: list[str]

    def reset(self) -> None: ...

    def act(self, state: WideAreaState) -> np.ndarray: ...


class NoWideArea:
    """Local control only."""

    channels: list[str] = []

    def reset(self) -> None:
        pass

    def act(self, state: WideAreaState) -> np.ndarray:
        return np.zeros(0)


@dataclass
class Supervisor:
    """Keeps a wide-area controller's output safe; falls back to local control alone when needed.

    * each channel is clipped to [-limit, limit] (default 0.1 pu, the paper's Fig. 9);
    * a non-finite answer, or one beyond ``reject`` x limit on any channel, is refused: u_wac = 0;
    * measurements older than ``stale_after`` seconds (losses, latency) also mean u_wac = 0.
    Every fall-back is logged with its time and reason.
    """

    limit: float | dict[str, float] = 0.1
    reject: float = 10.0
    stale_after: float = 0.25
    log: list[tuple[float, str]] = field(default_factory=list)

    def limits(self, channels: list[str]) -> np.ndarray:
        if isinstance(self.limit, dict):
            return np.array([self.limit.get(c, 0.1) for c in channels])
        return np.full(len(channels), float(self.limit))

    def filter(self, t: float, channels: list[str], u: np.ndarray | None, state: WideAreaState | None) -> np.ndarray:
        lim = self.limits(channels)
        if state is None:
            return np.zeros(len(channels))
        if state.age > self.stale_after + 1e-9:
            self._note(t, f"stale measurements (age {state.age * 1e3:.0f} ms > {self.stale_after * 1e3:.0f} ms)")
            return np.zeros(len(channels))
        u = np.asarray(u, dtype=float)
        if u.shape != (len(channels),):
            self._note(t, f"controller returned shape {u.shape}, expected ({len(channels)},)")
            return np.zeros(len(channels))
        if not np.all(np.isfinite(u)):
            bad = [c for c, v in zip(channels, u) if not math.isfinite(v)]
            self._note(t, f"non-finite output on {', '.join(bad)}")
            return np.zeros(len(channels))
        over = np.abs(u) > self.reject * lim
        if np.any(over):
            bad = [f"{c} = {v:.3g}" for c, v, o in zip(channels, u, over) if o]
            self._note(t, f"out-of-range output ({', '.join(bad)})")
            return np.zeros(len(channels))
        return np.clip(u, -lim, lim)

    def _note(self, t: float, reason: str) -> None:
        # one entry per episode of the same reason, not one per frame
        if not self.log or self.log[-1][1] != reason:
            self.log.append((t, reason))


@dataclass
class EpisodeLog:
    t: np.ndarray
    channels: list[str]
    u_cmd: np.ndarray          # what the controller asked for
    u_applied: np.ndarray      # what reached the plant
    x: np.ndarray              # wide-area state seen at each instant (NaN rows before the first frame)
    fallbacks: list[tuple[float, str]]
    frames: dict[str, np.ndarray]   # every PMU channel as received at each instant
    timestamps: np.ndarray          # measurement time of the frame used at each instant


def run_closed_loop(sim: Simulator, controller: Controller, t_end: float,
                    measurements: WideAreaMeasurements | None = None, pmu: PMUConfig | None = None,
                    supervisor: Supervisor | None = None,
                    progress: Callable[[float], None] | None = None) -> EpisodeLog:
    """Run sim to t_end with the controller acting at every PMU reporting instant."""
    meas = measurements or wide_area_measurements(sim.system, pmu)
    sup = supervisor or Supervisor()
    controller.reset()
    channels = list(controller.channels)
    for c in channels:
        sim.input_slot(c)
    period = meas.stream.config.period
    if meas.stream.config.latency >= t_end - sim.t:
        sup._note(sim.t, f"PMU latency {meas.stream.config.latency:g} s is not shorter than the run "
                         f"({t_end - sim.t:g} s): no frame arrives, no wide-area control")
    base = {c: sim.get(c) for c in channels}      # set points under the wide-area signals
    k0 = int(math.floor(sim.t / period + 1e-9))
    n = int(math.floor(t_end / period + 1e-9)) - k0
    ts, ucmd, uapp, xs, raws, stamps = [], [], [], [], [], []
    nx = None
    for k in range(k0, k0 + n + 1):
        t = k * period
        if t > sim.t + 1e-12:
            sim.advance(t)
        meas.measure(t, sim.get)
        state = meas.state(t)
        u = controller.act(state) if state is not None else None
        applied = sup.filter(t, channels, u, state)
        for c, v in zip(channels, applied):
            sim.set(c, base[c] + v)
        if state is not None and nx is None:
            nx = state.x.size
        ts.append(t)
        u_row = np.full(len(channels), np.nan)
        if u is not None and np.size(u) == len(channels):
            u_row = np.asarray(u, dtype=float).reshape(-1)
        ucmd.append(u_row)
        uapp.append(applied)
        xs.append(state.x if state is not None else None)
        raws.append([state.raw[c] for c in meas.channels] if state is not None else [np.nan] * len(meas.channels))
        stamps.append(state.timestamp if state is not None else np.nan)
        if progress is not None:
            progress(t)
    if t_end > sim.t + 1e-12:
        sim.advance(t_end)
    nx = nx or 0
    X = np.array([x if x is not None else np.full(nx, np.nan) for x in xs]).reshape(len(xs), nx)
    U = np.array(ucmd).reshape(len(ts), len(channels)) if channels else np.zeros((len(ts), 0))
    A = np.array(uapp).reshape(len(ts), len(channels)) if channels else np.zeros((len(ts), 0))
    R = np.array(raws, dtype=float).reshape(len(ts), len(meas.channels))
    frames = {c: R[:, j] for j, c in enumerate(meas.channels)}
    return EpisodeLog(np.array(ts), channels, U, A, X, list(sup.log), frames, np.array(stamps))
