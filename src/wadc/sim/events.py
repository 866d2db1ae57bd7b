"""Disturbances, applied by the simulator at their exact times.

Each event expands into timed actions; the integrator lands a step on every action time, applies it,
re-solves the network with states frozen (algebraic variables may jump, states may not) and records
the point again, so a result has two rows at an event time: just before and just after.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    from wadc.sim.simulator import Simulator

Action = tuple[float, str, Callable[["Simulator"], None]]


def _positive_time(name: str, value: float | None) -> None:
    if value is not None and (not math.isfinite(value) or value < 0):
        raise ValueError(f"{name} must be a finite time >= 0 s, got {value}")


def _finite_value(name: str, value: float) -> None:
    # checked when the event is added: a NaN found only when the action fires would stop the run midway
    if not math.isfinite(value):
        raise ValueError(f"event on {name}: value {value} is not finite")


@dataclass
class BusFault:
    """Shunt fault at a bus (three-phase through impedance r + jx, pu on the system base)."""

    bus: int
    t_on: float
    t_off: float | None = None
    r: float = 0.0
    x: float = 1e-5

    @property
    def end(self) -> float:
        """When the disturbance is over: cleared, or (a permanent fault) when the faulted system begins."""
        return self.t_on if self.t_off is None else self.t_off

    def actions(self, sim: Simulator) -> list[Action]:
        _positive_time("t_on", self.t_on)
        _positive_time("t_off", self.t_off)
        if self.t_off is not None and self.t_off <= self.t_on:
            raise ValueError(f"fault at bus {self.bus}: t_off {self.t_off} must be after t_on {self.t_on}")
        if self.r < 0 or self.x < 0 or (self.r == 0 and self.x == 0):
            raise ValueError(f"fault at bus {self.bus}: impedance r={self.r}, x={self.x} must be >= 0 and not both 0")
        k = sim.system.bus_position(self.bus)
        y = 1.0 / complex(self.r, self.x)
        out = [(self.t_on, f"fault on bus {self.bus}", lambda s: s.add_shunt(k, y))]
        if self.t_off is not None:
            out.append((self.t_off, f"fault cleared at bus {self.bus}", lambda s: s.add_shunt(k, -y)))
        return out


@dataclass
class BranchTrip:
    """Open a line or transformer (by its case id), optionally reclosing it later."""

    branch: str
    t: float
    t_reclose: float | None = None

    @property
    def end(self) -> float:
        return self.t if self.t_reclose is None else self.t_reclose

    def actions(self, sim: Simulator) -> list[Action]:
        _positive_time("t", self.t)
        _positive_time("t_reclose", self.t_reclose)
        k = sim.system.branches.index(self.branch)
        out = [(self.t, f"trip {self.branch}", lambda s: s.set_branch(k, False))]
        if self.t_reclose is not None:
            if self.t_reclose <= self.t:
                raise ValueError(f"branch {self.branch}: reclose time must be after the trip time")
            out.append((self.t_reclose, f"reclose {self.branch}", lambda s: s.set_branch(k, True)))
        return out


@dataclass
class InputStep:
    """Set (or, with ``relative``, add to) a settable input such as 'G2.exc.vref' at time t."""

    name: str
    value: float
    t: float
    relative: bool = False

    @property
    def end(self) -> float:
        return self.t

    def actions(self, sim: Simulator) -> list[Action]:
        _positive_time("t", self.t)
        _finite_value(self.name, self.value)
        sim.input_slot(self.name)  # fail early on unknown names

        def act(s: Simulator) -> None:
            s.set(self.name, s.get(self.name) + self.value if self.relative else self.value)
        return [(self.t, f"step {self.name}", act)]


@dataclass
class InputPulse:
    """Add ``value`` to an input for ``duration`` seconds from t (e.g. a Vref pulse), then restore it."""

    name: str
    value: float
    t: float
    duration: float

    @property
    def end(self) -> float:
        return self.t + self.duration

    def actions(self, sim: Simulator) -> list[Action]:
        _positive_time("t", self.t)
        _finite_value(self.name, self.value)
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"pulse on {self.name}: duration must be > 0 s")
        sim.input_slot(self.name)
        return [(self.t, f"pulse on {self.name}", lambda s: s.set(self.name, s.get(self.name) + self.value)),
                (self.t + self.duration, f"pulse off {self.name}",
                 lambda s: s.set(self.name, s.get(self.name) - self.value))]


@dataclass
class InputSeries:
    """Drive an input from a time series (zero-order hold), e.g. the wind speed 'WF.wind' in m/s."""

    name: str
    times: list[float]
    values: list[float]

    @property
    def end(self) -> float:
        return max(self.times)

    def actions(self, sim: Simulator) -> list[Action]:
        sim.input_slot(self.name)
        if len(self.times) != len(self.values) or not self.times:
            raise ValueError(f"series on {self.name}: times and values must be non-empty and of equal length")
        if any(b <= a for a, b in zip(self.times, self.times[1:])):
            raise ValueError(f"series on {self.name}: times must increase")
        for t, v in zip(self.times, self.values):
            _positive_time("t", t)
            if not math.isfinite(v):
                raise ValueError(f"series on {self.name}: value at t = {t} is not finite")
        return [(t, f"{self.name} = {v:g}", (lambda s, v=v: s.set(self.name, v)))
                for t, v in zip(self.times, self.values)]


@dataclass
class ParameterChange:
    """Change a device parameter (e.g. device 'G1.exc', parameter 'KA') at time t."""

    device: str
    param: str
    value: float
    t: float

    @property
    def end(self) -> float:
        return self.t

    def actions(self, sim: Simulator) -> list[Action]:
        _positive_time("t", self.t)
        sim.check_parameter(self.device, self.param, self.value)   # same rules as the case file, up front
        return [(self.t, f"{self.device}.{self.param} = {self.value}",
                 lambda s: s.set_parameter(self.device, self.param, self.value))]


Event = BusFault | BranchTrip | InputStep | InputPulse | InputSeries | ParameterChange


def disturbance_end(events, default: float = 1.0) -> float:
    """When the last of ``events`` is over (their ``end``): where a ringdown's damping window can start."""
    return max((float(e.end) for e in events), default=default)
