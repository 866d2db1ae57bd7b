"""Errors wadc raises on purpose.

Every error a user can cause by their input names *where* (file, component, field) and *why*;
the CLI prints these messages without a traceback.
"""

from __future__ import annotations


class WadcError(Exception):
    """Base class of every error wadc raises deliberately."""


class CaseError(WadcError):
    """A case file (or case data built in code) is invalid.

    ``problems`` lists one human-readable line per problem, each naming the component and field.
    """

    def __init__(self, source: str, problems: list[str]):
        self.source = source
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"invalid case {source}:\n{lines}")


class PowerFlowError(WadcError):
    """Newton-Raphson power flow did not converge."""

    def __init__(self, message: str, iterations: int, worst_mismatch: float, where: str):
        self.iterations = iterations
        self.worst_mismatch = worst_mismatch
        self.where = where
        super().__init__(
            f"{message}: after {iterations} iterations the worst mismatch is "
            f"{worst_mismatch:.3e} pu at {where}"
        )


class InitializationError(WadcError):
    """A device cannot be initialised from the power-flow operating point."""


class SimulationDiverged(WadcError):
    """The integrator could not converge; the results computed so far are kept on ``results``."""

    def __init__(self, time: float, equation: str, residual: float, results=None):
        self.time = time
        self.equation = equation
        self.residual = residual
        self.results = results
        super().__init__(
            f"simulation diverged at t = {time:.6f} s: worst residual {residual:.3e} in {equation} "
            f"(results up to the last converged step are kept)"
        )


class WeightsError(WadcError):
    """A saved controller-weights file is malformed."""


class LossOfSynchronism(SimulationDiverged):
    """A machine's rotor angle left the centre of inertia by more than the simulator's limit (a pole slip).

    A kind of :class:`SimulationDiverged`: the run stops, the results up to the detection are kept on
    ``results``; ``machine`` and ``angle_deg`` name the machine and its angle against the COI.
    """

    def __init__(self, time: float, machine: str, angle_deg: float, limit_deg: float, results=None):
        self.machine = machine
        self.angle_deg = angle_deg
        self.limit_deg = limit_deg
        WadcError.__init__(
            self, f"loss of synchronism at t = {time:.4f} s: {machine} is {angle_deg:.0f} deg from the centre "
            f"of inertia (limit {limit_deg:g} deg; the results computed so far are kept)")
        self.time = time
        self.equation = f"rotor angle {machine}.delta against the COI"
        self.residual = float("nan")
        self.results = results


class UsageError(WadcError):
    """A command-line option or API argument is out of range, inconsistent or cannot be honoured."""


class OutputError(WadcError):
    """An output path cannot be written (bad suffix, not writable, exists without --force)."""
