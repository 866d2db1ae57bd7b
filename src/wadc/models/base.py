"""What every device model declares, and how the simulator talks to it.

A model is one module holding, in one place, its parameters (:class:`Param`), its state, input and
output names, the initialisation from the power-flow operating point and two compiled kernels:

``output(P, I, x, V, w, Iinj)``
    algebraic outputs from states and inputs, written to the signal vector ``w``; network models add
    their current injection (pu on the system base) to ``Iinj``.
``deriv(P, I, x, V, w, dx)``
    state derivatives.

Kernels loop over all instances of the model. ``P`` holds one row of float parameters per instance
(declared parameters first, then derived constants), ``I`` one row of integer indices:

``I[k, 0]`` first state of instance k in ``x``; ``I[k, 1]`` first output slot in ``w``;
``I[k, 2]`` bus index (or -1); ``I[k, 3 + j]`` slot in ``w`` of input j.

The signal vector ``w`` is the only coupling between devices: an exciter's ``efd`` output slot *is* the
generator's ``efd`` input slot. Inputs left unconnected get slots of their own that the user (or a
controller) sets through the simulator.

Kernels run in a fixed order (:mod:`wadc.models.registry`): machines, stabilisers, exciters, governors,
loads; every output a kernel reads was written earlier in the same evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from wadc._jit import njit

# column layout of the integer index table
COL_STATE, COL_OUT, COL_BUS, COL_IN = 0, 1, 2, 3


@dataclass(frozen=True)
class Param:
    """A model parameter: its default (None = mandatory), meaning, unit/base and admissible range."""

    default: float | None
    info: str
    unit: str = "pu"
    positive: bool = False
    nonnegative: bool = False
    integer: bool = False
    choices: tuple | None = None


class ModelType:
    """Base class of device models. Subclasses are stateless descriptions; instances live in tables."""

    name: ClassVar[str]
    role: ClassVar[str]             # "machine", "exciter", "pss", "governor", "load"
    params: ClassVar[dict[str, Param]]
    derived: ClassVar[tuple[str, ...]] = ()   # extra P columns computed by `derive`
    states: ClassVar[tuple[str, ...]] = ()
    outputs: ClassVar[tuple[str, ...]] = ()
    inputs: ClassVar[tuple[str, ...]] = ()
    aliases: ClassVar[dict[str, str]] = {}    # accepted alternative parameter names
    #: fields naming another generator (a string id), resolved by wadc.sim.system, not parameters
    links: ClassVar[tuple[str, ...]] = ()

    # -- parameters ---------------------------------------------------------------------------------
    @classmethod
    def validate(cls, table: dict[str, Any], where: str) -> tuple[dict[str, float], list[str]]:
        """Check a parameter table; return (values, problems). ``where`` names the component."""
        problems: list[str] = []
        values: dict[str, float] = {}
        given = {cls.aliases.get(k, k): v for k, v in table.items() if k != "model" and k not in cls.links}
        for key in given:
            if key not in cls.params:
                problems.append(f"{where}, field '{key}': unknown parameter of {cls.name} "
                                f"(known: {', '.join(cls.params)})")
        for key, spec in cls.params.items():
            if key not in given:
                if spec.default is None:
                    problems.append(f"{where}, field '{key}': required parameter of {cls.name} is missing")
                    continue
                values[key] = float(spec.default)
                continue
            val = given[key]
            if isinstance(val, bool) or not isinstance(val, (int, float)):
                problems.append(f"{where}, field '{key}': must be a number ({spec.unit}), got {val!r}")
                continue
            val = float(val)
            if not math.isfinite(val):
                problems.append(f"{where}, field '{key}': must be finite, got {val}")
            elif spec.positive and val <= 0:
                problems.append(f"{where}, field '{key}': must be > 0 ({spec.info}), got {val:g}")
            elif spec.nonnegative and val < 0:
                problems.append(f"{where}, field '{key}': must be >= 0 ({spec.info}), got {val:g}")
            elif spec.integer and val != int(val):
                problems.append(f"{where}, field '{key}': must be an integer, got {val:g}")
            elif spec.choices is not None and val not in spec.choices:
                problems.append(f"{where}, field '{key}': must be one of {spec.choices}, got {val:g}")
            values[key] = val
        if not problems:
            problems += cls.check(values, where)
        return values, problems

    @classmethod
    def check(cls, v: dict[str, float], where: str) -> list[str]:
        """Cross-parameter checks (e.g. a minimum above its maximum)."""
        return []

    @classmethod
    def limits_ordered(cls, v: dict[str, float], where: str, *pairs: tuple[str, str]) -> list[str]:
        return [f"{where}, field '{lo}': {v[lo]:g} is above {hi} = {v[hi]:g}"
                for lo, hi in pairs if v[lo] > v[hi]]

    @classmethod
    def derive(cls, v: dict[str, float], ctx: dict[str, float]) -> dict[str, float]:
        """Derived constants appended to the parameter row; ``ctx`` carries bases (Sn/Sb, fn)."""
        return {}

    # Models that share a kernel (e.g. DC1A and EXDC2) share a table and its column layout.
    table: ClassVar[str] = ""
    layout: ClassVar[tuple[str, ...] | None] = None   # None: params then derived
    wiring: ClassVar[dict[str, tuple[str, str] | None]] = {}  # input -> (role, output) or None (user slot)
    limited_states: ClassVar[dict[str, tuple[str, str]]] = {}  # state -> (min column, max column)
    #: limited state -> the output its limits are multiplied by (limits that move with a signal)
    limit_scale: ClassVar[dict[str, str]] = {}

    @classmethod
    def limit_scales(cls, v: dict[str, float]) -> dict[str, str]:
        """:attr:`limit_scale` of an instance with parameters ``v`` (a parameter may fix the limits)."""
        return cls.limit_scale

    @classmethod
    def columns(cls) -> tuple[str, ...]:
        return cls.layout if cls.layout is not None else tuple(cls.params) + tuple(cls.derived)

    @classmethod
    def canonical(cls, v: dict[str, float], ctx: dict[str, float]) -> dict[str, float]:
        """Values of every column; models sharing a table translate their parameters here."""
        return {**v, **cls.derive(v, ctx)}

    @classmethod
    def row(cls, v: dict[str, float], ctx: dict[str, float]) -> np.ndarray:
        c = cls.canonical(v, ctx)
        return np.array([c[k] for k in cls.columns()], dtype=np.float64)

    @classmethod
    def col(cls, name: str) -> int:
        """Column of a parameter or derived constant in the P table."""
        return cls.columns().index(name)

    @classmethod
    def sources(cls, v: dict[str, float]) -> dict[str, tuple[str, str] | None]:
        """Where each input comes from: (role of a device on the same generator, its output) or None."""
        return dict(cls.wiring)

    @classmethod
    def initialize(cls, inst: "Instance", row: np.ndarray, x: np.ndarray, w: np.ndarray,
                   V: complex, S: complex) -> set[int]:
        """Set own states (x) and outputs/upstream inputs (w) for steady state; return inactive states."""
        raise NotImplementedError


@dataclass
class Instance:
    """One device in a built system: its model, ids and where its variables live."""

    model: type[ModelType]
    name: str                     # e.g. "G1" or "G1.exc"
    values: dict[str, float]
    bus: int = -1                 # bus index
    state0: int = 0               # first state index
    out0: int = 0                 # first output slot
    inputs: dict[str, int] = field(default_factory=dict)  # input name -> slot in w
    owner: str = ""               # generator id a controller belongs to
    row: int = 0                  # position in its model table

    def state(self, name: str) -> int:
        return self.state0 + self.model.states.index(name)

    def output(self, name: str) -> int:
        return self.out0 + self.model.outputs.index(name)


# ---- small compiled building blocks shared by the kernels -------------------------------------------

@njit(cache=True, inline="always")
def antiwindup_rhs(rhs, x, lo, hi):
    """Non-windup limiter on a lag state: the derivative stops pushing past a limit."""
    if x >= hi and rhs > 0.0:
        return 0.0
    if x <= lo and rhs < 0.0:
        return 0.0
    return rhs


@njit(cache=True, inline="always")
def leadlag_out(u, x, T1, T2):
    """Output of (1+sT1)/(1+sT2) with state x (dx/dt = (u-x)/T2); T2 = 0 means pass-through."""
    if T2 <= 0.0:
        return u
    return T1 / T2 * u + (1.0 - T1 / T2) * x


@njit(cache=True, inline="always")
def clip(v, lo, hi):
    return min(max(v, lo), hi)
