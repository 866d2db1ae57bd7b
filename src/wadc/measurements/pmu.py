"""The PMU layer between the simulator and the wide-area controllers.

Controllers never read simulator internals: they get frames. A frame is taken at each reporting instant
(IEEE C37.118.1 rates; 60 Hz systems: 10, 12, 15, 20, 30, 60 frames/s), carries its timestamp, may be
lost (probability ``loss``), gets additive Gaussian noise (``noise``, in the channel's unit) and arrives
after ``latency`` + |N(0, jitter)| seconds. The receiver keeps the newest frame (by timestamp) that has
arrived; a lost frame leaves the previous one in place, so its age grows: nothing is silently refreshed.
All randomness comes from one seeded generator.

The wide-area state of the paper (Section III): x_G = COI-referenced speeds of the synchronous machines
(eqs. 6-8, weights M_i = 2 H_i S_i), x_w = [omega_j, Edot_j / E_j] of each wind farm: omega_j the
frequency at the farm's terminal (the "speed" of the farm seen as a negative load, eq. 13) against the
COI, Edot_j/E_j from successive frames of the terminal voltage magnitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

@dataclass
class PMUConfig:
    rate: float = 60.0        # frames per second
    latency: float = 0.05     # fixed part of the communication delay, s
    jitter: float = 0.0       # standard deviation of the random extra delay (>= 0), s
    loss: float = 0.0         # probability that a frame never arrives
    noise: float = 0.0        # standard deviation of additive noise, channel units
    seed: int = 0

    def __post_init__(self):
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"PMU rate must be a positive number of frames/s, got {self.rate}")
        for name in ("latency", "jitter", "noise"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"PMU {name} must be >= 0, got {v}")
        if not 0 <= self.loss < 1:
            raise ValueError(f"PMU loss must be a probability in [0, 1), got {self.loss}")

    @property
    def period(self) -> float:
        return 1.0 / self.rate


@dataclass
class Frame:
    timestamp: float          # measurement time
    arrival: float
    values: np.ndarray        # one value per channel


@dataclass
class PMUStream:
    """Frames of a fixed set of simulator channels (state, signal or bus<ID>.v / .angle names)."""

    channels: list[str]
    config: PMUConfig = field(default_factory=PMUConfig)

    def __post_init__(self):
        self.rng = np.random.default_rng(self.config.seed)
        self.in_flight: list[Frame] = []
        self.latest: Frame | None = None
        self.sent = 0
        self.lost = 0

    def measure(self, t: float, read) -> None:
        """Take a frame at time t; ``read(name)`` returns the true value of a channel."""
        cfg = self.config
        values = np.array([read(c) for c in self.channels], dtype=float)
        if cfg.noise > 0:
            values = values + self.rng.normal(0.0, cfg.noise, values.size)
        delay = cfg.latency + (abs(self.rng.normal(0.0, cfg.jitter)) if cfg.jitter > 0 else 0.0)
        self.sent += 1
        if cfg.loss > 0 and self.rng.random() < cfg.loss:
            self.lost += 1
            return
        self.in_flight.append(Frame(t, t + delay, values))

    def receive(self, t: float) -> Frame | None:
        """The newest frame that has arrived by time t (or None before the first)."""
        keep = []
        for fr in self.in_flight:
            if fr.arrival <= t + 1e-9:
                if self.latest is None or fr.timestamp > self.latest.timestamp:
                    self.latest = fr
            else:
                keep.append(fr)
        self.in_flight = keep
        return self.latest


@dataclass
class WideAreaState:
    """What the paper's controller sees at one control instant (all from PMU frames)."""

    t: float                  # control instant
    timestamp: float          # measurement time of the frame used
    x_G: np.ndarray           # COI-referenced machine speeds, pu
    x_w: np.ndarray           # per farm: [omega_j - omega_COI, Edot_j/E_j (1/s)]
    raw: dict[str, float]     # every channel of the frame

    @property
    def age(self) -> float:
        return self.t - self.timestamp

    @property
    def x(self) -> np.ndarray:
        return np.concatenate([self.x_G, self.x_w])


class WideAreaMeasurements:
    """Builds the wide-area state from a PMU stream of machine speeds, farm speeds and voltages.

    ``inertia`` (MW s per machine, 2 H S) is static data a WAMS operator has, not simulator state.
    """

    def __init__(self, machines: list[str], inertia: list[float], farms: list[str] = (),
                 farm_buses: list[int] = (), extra: list[str] = (), config: PMUConfig | None = None):
        self.machines = list(machines)
        self.farms = list(farms)
        self.M = np.asarray(inertia, dtype=float)
        channels = [f"{m}.omega" for m in machines]
        channels += [f"{f}.f" for f in farms]       # PMU frequency at the farm's terminal, pu
        channels += [f"bus{b}.v" for b in farm_buses]
        channels += [c for c in dict.fromkeys(extra) if c not in channels]    # a channel is sent once
        self.stream = PMUStream(channels, config or PMUConfig())
        self._prev: tuple[float, np.ndarray] | None = None
        self._edot = np.zeros(len(self.farms))

    @property
    def channels(self) -> list[str]:
        return self.stream.channels

    def measure(self, t: float, read) -> None:
        self.stream.measure(t, read)

    def state(self, t: float) -> WideAreaState | None:
        fr = self.stream.receive(t)
        if fr is None:
            return None
        n, nf = len(self.machines), len(self.farms)
        w = fr.values[:n]
        coi = float(np.dot(self.M, w) / self.M.sum())
        x_G = w - coi
        E = fr.values[n + nf:n + 2 * nf]
        if self._prev is not None and fr.timestamp > self._prev[0]:
            dt = fr.timestamp - self._prev[0]
            self._edot = (E - self._prev[1]) / (dt * np.maximum(E, 1e-3))
        if self._prev is None or fr.timestamp > self._prev[0]:
            self._prev = (fr.timestamp, E.copy())
        x_w = np.column_stack([fr.values[n:n + nf] - coi, self._edot]).ravel() if nf else np.zeros(0)
        return WideAreaState(t=t, timestamp=fr.timestamp, x_G=x_G, x_w=x_w,
                             raw=dict(zip(self.stream.channels, fr.values)))


def wide_area_measurements(system, config: PMUConfig | None = None, extra: list[str] = ()) -> WideAreaMeasurements:
    """The paper's measurement set for a built system: every machine's speed, every farm's speed and voltage."""
    machines = [i.name for i in system.instances if i.model.role == "machine"]
    inertia = [i.values["H"] * 2 * g.mva_base for i in system.instances if i.model.role == "machine"
               for g in system.case.generator if g.id == i.name]
    farms = [f.id for f in system.case.wind_farm]
    buses = [f.bus for f in system.case.wind_farm]
    # PMUs also report every machine's terminal P, Q, every farm's P, Q and the voltage phasors of the
    # generator and farm buses: the default placement of wadc.analysis.energy.EnergyEstimator
    pmu_buses = sorted({g.bus for g in system.case.generator} | set(buses))
    powers = [f"{m}.{q}" for m in machines for q in ("Pe", "Qe")] + [f"{f}.{q}" for f in farms for q in ("P", "Q")]
    powers += [f"bus{b}.{q}" for b in pmu_buses for q in ("v", "angle")]
    return WideAreaMeasurements(machines, inertia, farms, buses, extra=powers + list(extra), config=config)
