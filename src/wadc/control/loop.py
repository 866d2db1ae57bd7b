"""Two-level control in the loop (the paper's eq. 14): u = u_loc + u_wac (+ set points).

The local level lives in the plant models (PSS and AVR at each exciter's summing junction, MPPT/droop and
voltage support in the wind farm). The wide-area level adds ``u_wac`` on the auxiliary inputs of the
actuators: each exciter's ``vaux`` (dVt_wac) and the farm's ``dp_wac`` / ``dq_wac``. At every PMU
reporting instant the loop measures, hands the controller the newest wide-area state that has arrived,
passes its answer through the :class:`Supervisor` and sets the actuators.

A controller is any object with ``channels`` (actuator input names), ``reset()`` and
``act(state) -> array`` (one value per channel); it sees only :class:`WideAreaState` objects, and, if it
has ``observe_applied(applied, commanded)``, what the supervisor let through to the plant (a learning
controller must not learn from actions that never reached it).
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
class HarmDetector:
    """Ramps the wide-area signals out when the oscillation grows under them, and back in on recovery.

    Measure: the mean square of the COI speeds in the frames, e = sum_i w_i omega~_i^2 (pu^2), with w_i equal
    by default or the inertia shares M_i / sum M (``Supervisor.weights``: then e is the kinetic part of the
    energy function per unit inertia); available from every frame, without a network model. Its envelope (maximum over a
    ``window``, about one inter-area period) is compared with the envelope one window earlier: a ratio above ``growth`` while the wide-area level is acting (the oscillation
    grows, or persists instead of decaying as local control alone would make it) trips the detector. Only windows that lie wholly
    after the onset of the swing (the first frame above ``floor`` after a quiet window) are compared, so a
    disturbance arriving from rest is not mistaken for growth. It then ramps the wide-area output
    to zero over ``ramp`` seconds (local control alone remains), and re-admits it (ramping in) once the frames
    are fresh and the envelope has not grown for ``hold`` seconds; ``hold`` doubles after every trip and after
    ``max_trips`` trips the WAC stays out, so a controller that harms again is not given room again.
    """

    window: float = 1.0           # s: e = omega~^2 peaks twice per cycle, so half an inter-area period of
                                  # kundur-wind (1.5-1.9 s) and a little more holds one peak
    growth: float = 0.9           # envelope ratio between consecutive windows that counts as harm: 0.9 = the
                                  # oscillation energy fell by less than 10 % in a window (zeta below ~0.015)
    floor: float = 1e-7           # pu^2 (COI speeds of about 3e-4 pu): smaller swings are not judged
    ramp: float = 0.5             # s to ramp the wide-area level out or in
    hold: float = 3.0             # s without growth before re-admission (doubled after each trip)
    settle: float = 0.3           # s after the onset before the first window that is compared (the fault itself is not judged)
    max_trips: int = 2            # after this many trips the WAC stays out for the rest of the run
    local_decay: float | None = None   # 1/s: decay rate of the envelope under local control alone (2 sigma of PSS
                                       # alone's inter-area mode; the Supervisor sets it from its latency schedule)
    slower: float = 0.8           # harm also when e decays at less than this share of local_decay: on case 2, PSS
                                  # alone's fitted rate is 1.03-1.10/s against the linear 1.08/s
    span: float = 3.0             # s of e's peaks in the decay-rate fit (4 peaks of e at 0.64 Hz)
    significant: float = 0.01     # ... judged while the envelope is above this share of the swing's peak (speeds
                                  # above ~10 % of their peak): a finished ringdown is left to its local modes

    def __post_init__(self):
        for name in ("window", "growth", "ramp", "hold", "settle"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"HarmDetector.{name} must be a positive number, got {v}")
        if self.local_decay is not None and not (math.isfinite(self.local_decay) and self.local_decay > 0):
            raise ValueError(f"HarmDetector.local_decay must be a positive decay rate (1/s) or None, got {self.local_decay}")
        if not 0 < self.slower < 1 or not 0 <= self.significant < 1:
            raise ValueError(f"HarmDetector.slower must be in (0, 1) and significant in [0, 1), got {self.slower}, "
                             f"{self.significant}")
        if self.growth < 0.5:
            raise ValueError(f"HarmDetector.growth must be >= 0.5 (a ratio of energy envelopes over one window; "
                             f"a well-damped swing gives about 0.3), got {self.growth}")
        self.reset()

    def reset(self) -> None:
        self.history: list[tuple[float, float]] = []
        self.scale = 1.0
        self.admitted = True
        self.trips = 0
        self.calm_since: float | None = None
        self.acted = False
        self.onset: float | None = None
        self.quiet_since: float | None = -math.inf
        self.peak = 0.0
        self.long: list[tuple[float, float]] = []

    def decay_rate(self) -> float | None:
        """Decay rate (1/s) of e from a least-squares fit of log e at its local maxima over the last ``span``
        seconds (e peaks twice per cycle, at unequal heights: one window's maximum against the previous one's
        is too noisy to compare with a rate); None with fewer than 4 peaks."""
        if len(self.long) < 3:
            return None
        t = np.array([a for a, _ in self.long])
        e = np.array([b for _, b in self.long])
        k = np.flatnonzero((e[1:-1] >= e[:-2]) & (e[1:-1] > e[2:])) + 1
        if k.size < 4 or t[k[-1]] - t[k[0]] < 0.5 * self.span or np.any(e[k] <= 0):
            return None
        return float(-np.polyfit(t[k], np.log(e[k]), 1)[0])

    def envelopes(self, now: float) -> tuple[float, float]:
        cur = [e for t, e in self.history if t > now - self.window]
        prev = [e for t, e in self.history if now - 2 * self.window < t <= now - self.window]
        return (max(cur) if cur else 0.0), (max(prev) if prev else 0.0)

    def update(self, t: float, state: WideAreaState, weights: np.ndarray | None, dt: float,
               fresh: bool, note: Callable[[float, str], None]) -> float:
        """Feed one control instant; returns the factor (0..1) on the wide-area output."""
        x = np.asarray(state.x_G, dtype=float)
        w = weights if weights is not None and len(weights) == len(x) else np.full(len(x), 1.0 / max(1, len(x)))
        now = state.timestamp
        if not self.history or now > self.history[-1][0]:
            e = float(w @ (x * x))
            self.history.append((now, e))
            while self.history and self.history[0][0] < now - 2 * self.window:
                self.history.pop(0)
            if self.local_decay is not None:
                self.long.append((now, e))
                while self.long and self.long[0][0] < now - self.span:
                    self.long.pop(0)
            if e < self.floor:
                if self.quiet_since is None:
                    self.quiet_since = now
            else:
                if self.quiet_since is not None and (self.onset is None or now - self.quiet_since >= self.window):
                    self.onset = now
                    self.peak = 0.0
                self.quiet_since = None
        cur, prev = self.envelopes(now)
        judged = self.onset is not None and now - self.onset >= self.settle + 2 * self.window
        if self.onset is not None and now - self.onset >= self.settle:
            self.peak = max(self.peak, cur)
        growing = judged and prev > self.floor and cur > self.growth * prev
        slow = None
        if (self.local_decay is not None and not growing and self.onset is not None and self.acted
                and now - self.onset >= self.settle + self.span and cur > self.floor
                and cur >= self.significant * self.peak):
            rate = self.decay_rate()      # only while the swing is sizeable, over windows wholly after the onset
            if rate is not None and rate < self.slower * self.local_decay:
                slow = rate
        if self.admitted:
            if (growing or slow is not None) and self.acted:
                self.admitted = False
                self.trips += 1
                self.calm_since = None
                final = "; it stays out for the rest of the run" if self.trips >= self.max_trips else ""
                if growing:
                    note(t, f"harm detector: oscillation energy x{cur / prev:.2f} in {self.window:g} s (bound "
                            f"{self.growth:g}) under wide-area action; ramping the WAC out, local control only{final}")
                else:
                    note(t, f"harm detector: oscillation energy decaying at {slow:.2f}/s, slower than {self.slower:g} x "
                            f"the {self.local_decay:.2f}/s of local control alone, under wide-area action; ramping the "
                            f"WAC out, local control only{final}")
        else:
            if growing or not fresh:
                self.calm_since = None
            elif self.calm_since is None:
                self.calm_since = t
            elif self.trips < self.max_trips and t - self.calm_since >= self.hold * 2 ** (self.trips - 1):
                self.admitted = True
                note(t, f"harm detector: no growth for {t - self.calm_since:.1f} s and fresh frames; "
                        f"re-admitting the WAC")
        target = 1.0 if self.admitted else 0.0
        step = dt / self.ramp
        self.scale = min(target, self.scale + step) if target > self.scale else max(target, self.scale - step)
        return self.scale


@dataclass
class Supervisor:
    """Keeps a wide-area controller's output safe; falls back to local control alone when needed.

    * each channel is clipped to [-limit, limit] (default 0.1 pu, the paper's Fig. 9);
    * a non-finite answer, or one beyond ``reject`` x limit on any channel, is refused: u_wac = 0;
    * ``stale_after`` (s, default 0.25): measurements older than this (losses, latency) mean u_wac = 0.
      It is a setting of the deployment, not of the controller: set it above the communication latency
      for the wide-area level to act at all (the evaluation and pre-training do);
    * ``harm`` (a :class:`HarmDetector`, or None to switch it off): ramps the wide-area level out when the
      oscillation grows under it, or decays slower than under local control alone, and back in when it
      recovers;
    * ``schedule`` (a :class:`wadc.control.certify.LatencySchedule` of this controller, or None to switch it
      off): the gain alpha(frame age) certified on the linear plant; the frame age is the median over the
      last ``age_window`` seconds of control instants (robust to jitter and lost frames) and the gain ramps
      to its new value over ``ramp`` seconds. With a schedule, the harm detector's local-control yardstick
      (``HarmDetector.local_decay``) is the schedule's PSS-alone inter-area decay unless set.
    Every fall-back and re-admission is logged with its time and reason.
    """

    limit: float | dict[str, float] = 0.1
    reject: float = 10.0
    stale_after: float = 0.25
    harm: HarmDetector | None = field(default_factory=HarmDetector)
    weights: np.ndarray | None = None        # harm detector: weights of the machines' speeds (None: equal)
    log: list[tuple[float, str]] = field(default_factory=list)
    schedule: object | None = None           # LatencySchedule (control/certify.py)
    age_window: float = 0.5                  # s of control instants in the median frame age
    ramp: float = 0.5                        # s for the scheduled gain to move by 1

    def __post_init__(self):
        if not (math.isfinite(self.stale_after) and self.stale_after > 0):
            raise ValueError(f"Supervisor.stale_after must be a positive number of seconds, got {self.stale_after}")
        for name in ("age_window", "ramp"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Supervisor.{name} must be a positive number of seconds, got {v}")
        if self.schedule is not None and not hasattr(self.schedule, "alpha"):
            raise ValueError(f"Supervisor.schedule must be a LatencySchedule (control/certify.py), got "
                             f"{type(self.schedule).__name__}")
        if self.schedule is not None and self.harm is not None and self.harm.local_decay is None:
            self.harm.local_decay = self.schedule.local_decay
        self._t_last: float | None = None
        self._ages: list[tuple[float, float]] = []
        self.alpha: float | None = None          # the scheduled gain now (None before the first frame)
        self._alpha_target: float | None = None

    def reset(self) -> None:
        self.log.clear()
        self._t_last = None
        self._ages = []
        self.alpha = None
        self._alpha_target = None
        if self.harm is not None:
            self.harm.reset()

    def _scheduled(self, t: float, state: WideAreaState, dt: float) -> float:
        """The latency schedule's gain at this instant (ramped), logging every change of its target."""
        self._ages.append((t, state.age))
        while self._ages and self._ages[0][0] <= t - self.age_window:
            self._ages.pop(0)
        age = float(np.median([a for _, a in self._ages]))
        target = float(self.schedule.alpha(age))
        if target != self._alpha_target:
            rng = self.schedule.certified_range()
            if target == 0.0:
                within = (f"beyond the {rng:.2f} s this controller is certified for" if rng >= 0 else
                          "and this controller is not certified at any latency")
                self._note(t, f"latency schedule: frame age {age:.2f} s {within}; local control only")
            elif target < 1.0:
                self._note(t, f"latency schedule: frame age {age:.2f} s, wide-area gain x{target:.2f} (certified on "
                              f"the linear plant)")
            elif self._alpha_target is not None:
                self._note(t, f"latency schedule: frame age {age:.2f} s, full wide-area gain")
            self._alpha_target = target
        if self.alpha is None:
            self.alpha = target
        step = dt / self.ramp
        self.alpha = min(target, self.alpha + step) if target > self.alpha else max(target, self.alpha - step)
        return self.alpha

    def limits(self, channels: list[str]) -> np.ndarray:
        if isinstance(self.limit, dict):
            return np.array([self.limit.get(c, 0.1) for c in channels])
        return np.full(len(channels), float(self.limit))

    def filter(self, t: float, channels: list[str], u: np.ndarray | None, state: WideAreaState | None) -> np.ndarray:
        lim = self.limits(channels)
        dt = 0.0 if self._t_last is None else max(0.0, t - self._t_last)
        self._t_last = t
        if state is None:
            return np.zeros(len(channels))
        fresh = state.age <= self.stale_after + 1e-9
        scale = 1.0
        if self.harm is not None and channels:
            scale = self.harm.update(t, state, self.weights, dt, fresh, self._note)
        if self.schedule is not None and channels:
            scale *= self._scheduled(t, state, dt)
        if not fresh:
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
        out = scale * np.clip(u, -lim, lim)
        if self.harm is not None and np.any(out != 0.0):
            self.harm.acted = True
        return out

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
    observe = getattr(controller, "observe_applied", None)    # a learning controller must know what reached the plant
    sup.reset()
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
        if observe is not None:
            observe(applied, u)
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
