"""The case format: a readable, diffable description of a power system and its dynamic devices.

All electrical quantities follow the conventions of PSS/E and ANDES:

* network data (lines, transformers) in per unit on the system base (``system.base_mva``) and the bus
  base voltage, except where a field says otherwise (transformer ``x`` on its own ``mva_base``);
* powers of loads, shunts and generator dispatch in MW / Mvar;
* dynamic-model parameters in per unit on the machine base (``mva_base`` of the generator),
  time constants in seconds.

Device parameters (``machine``, ``exciter``, ``pss``, ``governor``) are tables with a ``model`` key; their
fields are checked by the model itself (:mod:`wadc.models`), which owns its equations and parameters.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator


class _Strict(BaseModel):
    # strict: a value of the wrong type is an error, not converted (`from = true` is not bus 1, `x = "0.11"`
    # not a number); an int is accepted for a float
    model_config = ConfigDict(extra="forbid", populate_by_name=True, allow_inf_nan=False, strict=True)


class System(_Strict):
    name: str = "unnamed"
    base_mva: float = Field(100.0, gt=0, description="system base power, MVA")
    frequency_hz: float = Field(60.0, gt=0, description="nominal frequency, Hz")
    description: str = ""


class Bus(_Strict):
    id: int = Field(description="unique bus number")
    name: str | None = None
    base_kv: float = Field(gt=0, description="base voltage, kV")
    v0: float = Field(1.0, gt=0, description="initial voltage guess (and slack/PV set point if none given), pu")
    angle0_deg: float = Field(0.0, description="initial angle guess; the slack bus angle, deg")
    area: int | None = None


def _nonzero_impedance(x, info):
    if x == 0.0 and info.data.get("r", 0.0) == 0.0:
        raise ValueError("r and x are both zero: a zero series impedance has no admittance")
    return x


class Line(_Strict):
    id: str | None = None
    from_bus: int = Field(alias="from")
    to_bus: int = Field(alias="to")
    r: float = Field(0.0, description="series resistance per circuit, pu on system base")
    x: float = Field(description="series reactance per circuit, pu on system base (negative: series "
                                 "compensation)")
    b: float = Field(0.0, description="total line charging per circuit, pu on system base")
    circuits: int = Field(1, ge=1, description="identical parallel circuits")
    in_service: bool = True

    @field_validator("x")
    @classmethod
    def _nonzero_impedance(cls, x, info):
        return _nonzero_impedance(x, info)


class Transformer(_Strict):
    id: str | None = None
    from_bus: int = Field(alias="from", description="winding-1 (tap) side")
    to_bus: int = Field(alias="to")
    r: float = Field(0.0, description="resistance, pu on mva_base")
    x: float = Field(description="leakage reactance, pu on mva_base (negative in some 3-winding equivalents)")
    b: float = Field(0.0, description="charging of the branch (MATPOWER/ANDES pi model), pu on system base")
    mva_base: float | None = Field(None, gt=0, description="base of r and x; system base if omitted")
    ratio: float = Field(1.0, gt=0, description="off-nominal turns ratio (from side)")
    phase_deg: float = 0.0
    in_service: bool = True

    @field_validator("x")
    @classmethod
    def _nonzero_impedance(cls, x, info):
        return _nonzero_impedance(x, info)


class Shunt(_Strict):
    id: str | None = None
    bus: int
    g_mw: float = Field(0.0, description="conductance at 1 pu voltage, MW")
    b_mvar: float = Field(0.0, description="susceptance at 1 pu voltage, Mvar (positive = capacitive)")


class Zip(_Strict):
    """Voltage dependence of a load: shares of constant impedance, current and power (sum 1)."""

    z: float = Field(0.0, ge=0, le=1)
    i: float = Field(0.0, ge=0, le=1)
    p: float = Field(1.0, ge=0, le=1)

    @field_validator("p")
    @classmethod
    def _sum_to_one(cls, p: float, info) -> float:
        total = info.data.get("z", 0.0) + info.data.get("i", 0.0) + p
        if not math.isclose(total, 1.0, abs_tol=1e-9):
            raise ValueError(f"ZIP shares z + i + p must sum to 1 (got {total:g})")
        return p


class Load(_Strict):
    id: str | None = None
    bus: int
    p_mw: float
    q_mvar: float = 0.0
    p_zip: Zip = Field(default_factory=Zip, description="voltage dependence of P in dynamics")
    q_zip: Zip = Field(default_factory=Zip, description="voltage dependence of Q in dynamics")
    v_threshold: float = Field(
        0.7, gt=0, le=1.0,
        description="below this voltage constant-P/I parts turn into constant impedance (PSS/E PQBRAK)")


class Generator(_Strict):
    id: str
    bus: int
    p_mw: float = Field(description="dispatch (ignored for the slack generator)")
    v_set: float = Field(gt=0, description="terminal voltage set point, pu")
    slack: bool = False
    mva_base: float = Field(gt=0, description="machine base, MVA")
    q_min_mvar: float | None = None
    q_max_mvar: float | None = None
    q_split_mvar: float | None = Field(
        None, description="reactive output in another engine's power flow, Mvar: only splits its bus's "
                          "solved reactive power where several generators hold one bus (the power flow "
                          "leaves that split undetermined; default by rating). All or none of a bus's "
                          "generators give it")
    machine: dict[str, Any] = Field(description="machine model table, e.g. {model = 'GENROU', H = 6.5, ...}")
    exciter: dict[str, Any] | None = None
    pss: dict[str, Any] | None = None
    governor: dict[str, Any] | None = None


class WindFarm(_Strict):
    """An aggregated wind farm: ``units`` identical turbines behind one machine model (pu on the farm base)."""

    id: str
    bus: int
    units: int = Field(gt=0, description="number of identical turbines")
    unit_mva: float = Field(gt=0, description="rating of one turbine, MVA")
    wind_speed: float = Field(gt=0, le=50, description="initial wind speed at hub height, m/s")
    q_mvar: float = Field(0.0, description="reactive power set point (stator), Mvar")
    model: dict[str, Any] = Field(description="wind-turbine model table, e.g. {model = 'DFIG', ...}")

    @property
    def mva_base(self) -> float:
        return self.units * self.unit_mva


class Variant(_Strict):
    """Changes applied on top of the base case, selected by name (``kundur-textbook --variant st1a``).

    ``exciter``, ``pss`` and ``governor`` replace that device on every generator; the string ``"none"``
    removes it. ``load_p_zip`` / ``load_q_zip`` override the voltage dependence of every load.
    """

    description: str = ""
    exciter: dict[str, Any] | Literal["none"] | None = None
    pss: dict[str, Any] | Literal["none"] | None = None
    governor: dict[str, Any] | Literal["none"] | None = None
    load_p_zip: Zip | None = None
    load_q_zip: Zip | None = None


class BusFaultEvent(_Strict):
    type: Literal["bus_fault"]
    bus: int
    t_on: float = Field(ge=0)
    t_off: float | None = Field(None, ge=0)
    r: float = Field(0.0, ge=0, description="fault resistance, pu system base")
    x: float = Field(1e-5, ge=0, description="fault reactance, pu system base")


class BranchTripEvent(_Strict):
    type: Literal["branch_trip"]
    branch: str
    t: float = Field(ge=0)
    t_reclose: float | None = Field(None, ge=0)


class InputStepEvent(_Strict):
    type: Literal["input_step"]
    name: str = Field(description="settable input, e.g. 'G2.exc.vref'")
    value: float
    t: float = Field(ge=0)
    relative: bool = False


class InputPulseEvent(_Strict):
    type: Literal["input_pulse"]
    name: str
    value: float = Field(description="added to the input for the duration")
    t: float = Field(ge=0)
    duration: float = Field(gt=0)


class InputSeriesEvent(_Strict):
    type: Literal["input_series"]
    name: str = Field(description="settable input, e.g. 'WF.wind' (m/s)")
    times: list[float] = Field(min_length=1)
    values: list[float] = Field(min_length=1)


class ParameterChangeEvent(_Strict):
    type: Literal["parameter_change"]
    device: str = Field(description="device name, e.g. 'G1.exc'")
    param: str
    value: float
    t: float = Field(ge=0)


EventSpec = Annotated[BusFaultEvent | BranchTripEvent | InputStepEvent | InputPulseEvent | InputSeriesEvent
                      | ParameterChangeEvent,
                      Field(discriminator="type")]


class Scenario(_Strict):
    """A named disturbance sequence, e.g. ``wadc simulate kundur-textbook --scenario fault-bus8``."""

    description: str = ""
    t_end: float = Field(20.0, gt=0, description="default simulated time, s")
    events: list[EventSpec] = Field(default_factory=list)


class Case(_Strict):
    system: System = Field(default_factory=System)
    bus: list[Bus]
    line: list[Line] = Field(default_factory=list)
    transformer: list[Transformer] = Field(default_factory=list)
    shunt: list[Shunt] = Field(default_factory=list)
    load: list[Load] = Field(default_factory=list)
    generator: list[Generator] = Field(default_factory=list)
    wind_farm: list[WindFarm] = Field(default_factory=list)
    variants: dict[str, Variant] = Field(default_factory=dict)
    scenarios: dict[str, Scenario] = Field(default_factory=dict)

    # not part of the file: where it came from, for error messages
    source: str = Field("<memory>", exclude=True)
    variant: str | None = Field(None, exclude=True)

    def bus_index(self) -> dict[int, int]:
        return {b.id: k for k, b in enumerate(self.bus)}
