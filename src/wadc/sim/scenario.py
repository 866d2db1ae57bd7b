"""Turning a case's scenario (plain data) into simulator events, and running it."""

from __future__ import annotations

from typing import Callable

from wadc.case.schema import (BranchTripEvent, BusFaultEvent, Case, InputPulseEvent, InputSeriesEvent,
                              InputStepEvent, ParameterChangeEvent, Scenario)
from wadc.errors import CaseError
from wadc.sim.events import BranchTrip, BusFault, Event, InputPulse, InputSeries, InputStep, ParameterChange
from wadc.sim.results import Results
from wadc.sim.simulator import Simulator


def scenario_of(case: Case, name: str) -> Scenario:
    try:
        return case.scenarios[name]
    except KeyError:
        raise CaseError(case.source, [f"scenario '{name}': not defined; defined scenarios: "
                                      f"{', '.join(sorted(case.scenarios)) or '(none)'}"]) from None


def to_events(scenario: Scenario) -> list[Event]:
    out: list[Event] = []
    for ev in scenario.events:
        if isinstance(ev, BusFaultEvent):
            out.append(BusFault(ev.bus, ev.t_on, ev.t_off, ev.r, ev.x))
        elif isinstance(ev, BranchTripEvent):
            out.append(BranchTrip(ev.branch, ev.t, ev.t_reclose))
        elif isinstance(ev, InputStepEvent):
            out.append(InputStep(ev.name, ev.value, ev.t, ev.relative))
        elif isinstance(ev, InputPulseEvent):
            out.append(InputPulse(ev.name, ev.value, ev.t, ev.duration))
        elif isinstance(ev, InputSeriesEvent):
            out.append(InputSeries(ev.name, list(ev.times), list(ev.values)))
        elif isinstance(ev, ParameterChangeEvent):
            out.append(ParameterChange(ev.device, ev.param, ev.value, ev.t))
    return out


def add_scenario(sim: Simulator, case: Case, name: str) -> Scenario:
    """Add a named scenario's events to a simulator; errors name the scenario and event."""
    scenario = scenario_of(case, name)
    for k, ev in enumerate(to_events(scenario)):
        try:
            sim.add(ev)
        except (KeyError, ValueError) as exc:
            msg = exc.args[0] if exc.args else str(exc)
            raise CaseError(case.source, [f"scenario '{name}', event #{k + 1}: {msg}"]) from None
    return scenario


def run_with_progress(sim: Simulator, t_end: float, progress: Callable[[float], None] | None = None,
                      chunk: float = 0.1) -> Results:
    """Run to t_end in chunks of simulated time, calling progress(t) after each."""
    # chunk ends on a grid from the start, and the last one exactly t_end: targets taken as sim.t + chunk
    # inherit the rounding of the adaptive step's ends, and the run stopped 1e-15 s short of t_end
    t0, k = sim.t, 1
    while sim.t < t_end - 1e-12:
        target = t0 + k * chunk
        sim.advance(t_end if target > t_end - 1e-9 else target)
        k += 1
        if progress is not None:
            progress(sim.t)
    return sim.results()
