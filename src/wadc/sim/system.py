"""Building a simulatable system from a case: device tables, signal wiring, admittances, initial point.

:func:`build_system` validates every device table, lays out states and signals, solves the power flow
and initialises every device so that all derivatives vanish at t = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from wadc.case.schema import Case
from wadc.case.loader import case_label
from wadc.errors import CaseError, InitializationError
from wadc.models.base import COL_IN, Instance, ModelType
from wadc.models.loads import ZIPLOAD
from wadc.models.registry import TABLES, lookup
from wadc.network.powerflow import PowerFlowResult, solve_power_flow
from wadc.network.ybus import Branches, build_branches, shunt_admittance
from wadc.sim import dae
from wadc.sim.sparse import Pattern

#: number of unknowns from which the sparse path is the default. Measured (docs/benchmarks.md): sparse is
#: faster at every size tried, from Kundur's 72 unknowns (continuous 1.3x, stepped 1.5x) to npcc (9.5x);
#: the dense path stays as the independent reference (``Simulator(..., sparse=False)``)
SPARSE_FROM = 0

#: random points (besides the initial one) at which :meth:`System.probed_pattern` evaluates the Jacobian
PROBE_POINTS = 12
PROBE_SEED = 20261214

ROLE_ORDER = ("machine", "pss", "exciter", "governor")
ROLE_SUFFIX = {"machine": "", "pss": ".pss", "exciter": ".exc", "governor": ".gov"}


@dataclass(frozen=True)
class Quantity:
    """A named quantity's place: ``kind`` "z" (a state), "w" (a signal), "bus_v", "bus_angle", "branch_p" or
    "branch_q"; ``index`` into z, w, the buses or the branches; ``scale`` from pu / rad to the name's unit."""
    kind: str
    index: int
    scale: float = 1.0


@dataclass
class System:
    """Everything the integrator needs, plus the names that make its vectors readable."""

    case: Case
    pf: PowerFlowResult
    instances: list[Instance]
    by_name: dict[str, Instance]
    tables: dict[str, tuple[np.ndarray, np.ndarray]]   # table -> (P, I)
    nx: int
    nb: int
    state_names: list[str]
    signal_names: list[str]
    input_slots: dict[str, int]          # user-settable signals (references, auxiliary inputs)
    inactive: np.ndarray                 # states without dynamics (zero time constants)
    branches: Branches
    y_shunt: np.ndarray                  # per-bus admittance of fixed shunts
    y_devices: np.ndarray                # per-bus admittance of machine Nortons and impedance loads
    x0: np.ndarray
    w0: np.ndarray
    V0: np.ndarray
    clamps: tuple[np.ndarray, np.ndarray, np.ndarray]
    bus_ids: list[int] = field(default_factory=list)
    #: generator -> the generator whose device also drives it (IEEEG1's syn2): one Jacobian block for both
    coupled: dict[str, str] = field(default_factory=dict)
    frequency_hz: float = 60.0
    base_mva: float = 100.0
    _pattern: Pattern | None = field(default=None, repr=False)
    _lu0: dict = field(default_factory=dict, repr=False)   # pattern kind -> pivot sequence at the initial point
    _probed: Pattern | None = field(default=None, repr=False)

    @property
    def sparse(self) -> bool:
        """Whether the simulator uses the sparse linear algebra by default (from SPARSE_FROM unknowns)."""
        return self.n >= SPARSE_FROM

    @property
    def n(self) -> int:
        return self.nx + 2 * self.nb

    def tabs(self) -> tuple:
        return tuple(self.tables[name] for name in dae.TABLE_ORDER)

    def ybus(self, branch_on: np.ndarray | None = None, extra: np.ndarray | None = None) -> np.ndarray:
        """Admittance matrix of the dynamic network: branches, shunts, machine Nortons, impedance loads,
        and ``extra`` per-bus admittances (faults)."""
        Y = self.branches.stamp(self.nb, branch_on)
        Y[np.diag_indices_from(Y)] += self.y_shunt + self.y_devices
        if extra is not None:
            Y[np.diag_indices_from(Y)] += extra
        return Y

    def ybus_csr(self, branch_on: np.ndarray | None = None, extra: np.ndarray | None = None) -> tuple:
        """:meth:`ybus` as the CSR triple (indptr, indices, data) the compiled code takes; the pattern (all
        branches, full diagonal) is the same whatever is switched, so Jacobian patterns stay valid."""
        diag = self.y_shunt + self.y_devices + (0.0 if extra is None else extra)
        return self.branches.stamp_csr(self.nb, branch_on, diag)

    def jacobian_pattern(self) -> Pattern:
        """Structural pattern of d[f; g]/dz. Devices couple only through the signals of their own generator
        and the voltage of their own bus, so each generator (or stand-alone device) with its bus forms a
        dense block (two generators one turbine drives, :attr:`coupled`, form one); the network adds the
        2 x 2 blocks of Y's pattern."""
        if self._pattern is None:
            nx, nb = self.nx, self.nb
            groups: dict[str, tuple[set[int], list[int]]] = {}
            for inst in self.instances:
                key = self.coupled.get(inst.owner, inst.owner) or "#" + inst.name
                buses, states = groups.setdefault(key, (set(), []))
                buses.add(inst.bus)
                states.extend(range(inst.state0, inst.state0 + len(inst.model.states)))
            rows, cols = [], []
            for buses, states in groups.values():
                idx = np.array(states + [nx + b for b in sorted(buses)] + [nx + nb + b for b in sorted(buses)],
                               dtype=np.int64)
                rows.append(np.repeat(idx, idx.size))
                cols.append(np.tile(idx, idx.size))
            yp, yj, _ = self.ybus_csr()
            yi = np.repeat(np.arange(nb), np.diff(yp))
            for a in (0, nb):
                for b in (0, nb):
                    rows.append(nx + a + yi)
                    cols.append(nx + b + yj)
            self._pattern = Pattern(self.n, np.concatenate(rows), np.concatenate(cols))
        return self._pattern

    def probed_pattern(self) -> Pattern:
        """The entries of d[f; g]/dz that are not zero: far fewer than :meth:`jacobian_pattern`'s dense
        generator blocks (ieee39: 1,474 against 5,324 entries, L + U 2.0k against 8.8k), so the simulator's
        iteration matrix is built with fewer colours and solved with a sparser LU.

        Kept whatever their values: each machine's own block (its states and its bus voltage) and the
        network's 2 x 2 blocks of Y. Elsewhere (exciter, PSS, governor, loads, and between the devices of a
        generator) an entry is kept if the Jacobian on the structural pattern is not zero there at the
        initial point or at one of PROBE_POINTS points with every unknown perturbed at random (seeded), so
        that a limiter active at one point (a clipped output has no derivative) does not hide it; a
        non-finite value counts as an entry. An entry missed all the same leaves the residual exact and
        makes Newton slower, not wrong; a step that fails, or a parameter change, moves the simulator to
        the structural pattern (:class:`~wadc.sim.simulator.Simulator`)."""
        if self._probed is None:
            full = self.jacobian_pattern()
            n, nx, nb = self.n, self.nx, self.nb
            keep = np.zeros(full.nnz, dtype=bool)
            col = np.repeat(np.arange(n), np.diff(full.jp))
            keep |= (full.ji >= nx) & (col >= nx)          # network blocks (Y), and nothing else there
            # each machine's own block (its states and its bus voltage, both ways) whatever the values: its
            # saturation couples the d and q axes only above a threshold (npcc: 57 such entries, a few of
            # them missed even by 12 random points)
            mach = np.zeros(n, dtype=bool)
            bus_of = np.full(n, -1, dtype=np.int64)
            own = np.full(n, -1, dtype=np.int64)
            for k, inst in enumerate(self.instances):
                if inst.model.role == "machine":
                    sl = slice(inst.state0, inst.state0 + len(inst.model.states))
                    mach[sl], bus_of[sl], own[sl] = True, inst.bus, k
            ri, cj = full.ji, col
            xr, xc = np.minimum(ri, nx - 1), np.minimum(cj, nx - 1)
            net_bus = lambda i: np.where(i >= nx, (i - nx) % max(nb, 1), -2)   # noqa: E731
            keep |= (ri < nx) & (cj < nx) & mach[xr] & (own[xr] == own[xc])
            keep |= (ri < nx) & (cj >= nx) & mach[xr] & (bus_of[xr] == net_bus(cj))
            keep |= (ri >= nx) & (cj < nx) & mach[xc] & (bus_of[xc] == net_bus(ri))
            rng = np.random.default_rng(PROBE_SEED)
            Y = self.ybus_csr()
            z0 = self.z0()
            jval = np.empty(full.nnz)
            tabs = self.tabs()
            for k in range(PROBE_POINTS + 1):
                z = z0.copy()
                if k:
                    z *= 1.0 + 0.5 * rng.uniform(-1.0, 1.0, n)
                    z += 0.1 * rng.uniform(-1.0, 1.0, n)
                dae.kernels(tabs, self.sparse).rhs_jacobian_sparse(z, nx, self.w0.copy(), tabs, Y, full.jp, full.ji,
                                                                   full.cptr, full.corder, jval, np.empty(n))
                keep |= ~(jval == 0.0)                      # NaN and inf included
            self._probed = Pattern(n, full.ji[keep], col[keep])
        return self._probed

    def z0(self) -> np.ndarray:
        return np.concatenate([self.x0, self.V0.real, self.V0.imag])

    def equation_name(self, i: int) -> str:
        """Readable name of row i of the DAE (for divergence messages)."""
        if i < 0:
            return "the iteration matrix (singular)"
        if i < self.nx:
            return f"d/dt {self.state_names[i]}"
        k = (i - self.nx) % self.nb
        part = "real" if i - self.nx < self.nb else "imaginary"
        return f"network current balance ({part} part) at bus {self.bus_ids[k]}"

    def bus_position(self, bus_id: int) -> int:
        if isinstance(bus_id, bool) or not isinstance(bus_id, (int, np.integer)):
            raise KeyError(f"bus {bus_id!r}: a bus is named by its integer id (e.g. 8), got a "
                           f"{type(bus_id).__name__}")
        try:
            return self.bus_ids.index(int(bus_id))
        except ValueError:
            raise KeyError(f"no bus {bus_id} in case {self.case.system.name}") from None

    def quantity(self, name: str) -> "Quantity":
        """Where a named quantity lives, for ``Simulator.get``, ``linearize(outputs=...)`` and ``Results[...]``
        alike. Names: a state ('G1.omega') or signal ('G1.Pe'); 'bus<ID>.v' (pu), 'bus<ID>.angle' (rad) or
        'bus<ID>.angle_deg' (deg); a branch's from-end flow as 'branch:<name>.p' / '.q' (pu system base) or
        '<name>.p_mw' / '<name>.q_mvar' (MW, Mvar: the results' column names)."""
        if name in self.signal_names:
            return Quantity("w", self.signal_names.index(name))
        if name in self.state_names:
            return Quantity("z", self.state_names.index(name))
        head, _, kind = name.rpartition(".")
        if head.startswith("bus") and head[3:].isdigit() and str(int(head[3:])) == head[3:] \
                and kind in ("v", "angle", "angle_deg"):
            k = self.bus_position(int(head[3:]))
            return Quantity("bus_v", k) if kind == "v" else \
                Quantity("bus_angle", k, 1.0 if kind == "angle" else float(np.rad2deg(1.0)))
        if head.startswith("branch:") and kind in ("p", "q"):
            return Quantity("branch_" + kind, self.branches.index(head[len("branch:"):]))
        if kind in ("p_mw", "q_mvar") and head in self.branches.names:
            return Quantity("branch_" + kind[0], self.branches.index(head), self.case.system.base_mva)
        hint = (" (a difference is written 'A - B', with spaces: branch names may hold '-')"
                if "-" in name and " - " not in name else "")
        raise KeyError(f"unknown quantity '{name}': use a state, a signal, bus<ID>.v, bus<ID>.angle (rad), "
                       f"bus<ID>.angle_deg, branch:<name>.p / .q (pu) or <name>.p_mw / .q_mvar{hint}")

    def rhs(self, z: np.ndarray, w: np.ndarray | None = None, Y: np.ndarray | None = None) -> np.ndarray:
        """[f; g] at z (w defaults to the initial signals and is updated in place)."""
        w = self.w0.copy() if w is None else w
        Y = self.ybus_csr() if Y is None else Y
        out = np.empty(self.n)
        nb = self.nb
        tabs = self.tabs()
        dae.kernels(tabs, self.sparse).dae_rhs(z, self.nx, w, tabs, Y, out, np.empty(nb, complex),
                                               np.empty(self.nx), np.empty(nb, complex), np.empty(nb, complex))
        return out


def _validate_devices(case: Case) -> tuple[list[tuple[str, str, type[ModelType], dict]], list[str]]:
    found, problems = [], []
    for g in case.generator:
        for role in ROLE_ORDER:
            table = g.machine if role == "machine" else getattr(g, role)
            if table is None:
                continue
            where = f"generator {g.id}, {role}"
            cls, p = lookup(role, table, where)
            if cls is None:
                problems += p
                continue
            values, p = cls.validate(table, where)
            problems += p
            found.append((g.id, role, cls, values))
    for f in case.wind_farm:
        where = f"wind_farm {f.id}, model"
        cls, p = lookup("wind", f.model, where)
        if cls is None:
            problems += p
            continue
        values, p = cls.validate(f.model, where)
        problems += p
        if not p and not values["v_cut_in"] <= f.wind_speed <= values["v_cut_out"]:
            problems.append(f"wind_farm {f.id}, field 'wind_speed': {f.wind_speed:g} m/s is outside the turbine's "
                            f"operating range [{values['v_cut_in']:g}, {values['v_cut_out']:g}] m/s")
        found.append((f.id, "wind", cls, values))
    for g in case.generator:
        if g.exciter is not None and g.machine.get("model", "").upper() == "GENCLS":
            problems.append(f"generator {g.id}, exciter: a GENCLS machine has constant EMF and takes no exciter")
        if g.pss is not None and g.exciter is None:
            problems.append(f"generator {g.id}, pss: a PSS needs an exciter to act on")
    problems += _device_links(case, [f for f in found if f[1] != "wind"])[1]
    return found, problems


def _device_links(case: Case, found) -> tuple[dict[str, tuple[str, str]], list[str]]:
    """Resolve the fields that name another generator (a model's ``links``, IEEEG1's ``syn2``): the map
    driven generator -> (driving generator, field), and the problems (unknown or own generator, a driven
    generator with a governor of its own, or driven twice)."""
    gens = {g.id: g for g in case.generator}
    driven: dict[str, tuple[str, str]] = {}
    problems: list[str] = []
    for gid, role, cls, _ in found:
        if role != "governor":        # the only links: a turbine's second machine
            continue
        table = getattr(gens[gid], role)
        for fld in cls.links:
            target = table.get(fld)
            if target is None:
                continue
            where = f"generator {gid}, {role}, field '{fld}'"
            if not isinstance(target, str) or target not in gens:
                problems.append(f"{where}: must name another generator of the case (got {target!r})")
            elif target == gid:
                problems.append(f"{where}: names its own generator; the second machine must be another one")
            elif gens[target].governor is not None:
                problems.append(f"{where}: generator {target} has a governor of its own "
                                f"({gens[target].governor.get('model')}); a machine takes one mechanical power")
            elif target in driven:
                problems.append(f"{where}: generator {target} is already driven by generator {driven[target][0]}")
            else:
                driven[target] = (gid, role)
    return driven, problems


def validate_case_devices(case: Case) -> None:
    """Raise CaseError if any device table is invalid (model names, parameters, combinations)."""
    _checked_devices(case)


def _wind_power_flow(case: Case, devices, enforce_q_limits: bool = True) -> tuple[PowerFlowResult, dict[str, complex]]:
    """Power flow with each wind farm at the output its wind speed gives (fixed point on P, ~3 passes)."""
    sbase = case.system.base_mva
    bidx = case.bus_index()
    farms = {f.id: f for f in case.wind_farm}
    models = {fid: (cls, values) for fid, role, cls, values in devices if role == "wind"}
    S = {fid: complex(min(1.0, (f.wind_speed / models[fid][1]["v_nom"]) ** 3) * models[fid][1]["p_max"],
                      f.q_mvar / f.mva_base) for fid, f in farms.items()}
    for _ in range(20):
        inj = np.zeros(len(case.bus), dtype=complex)
        for fid, f in farms.items():
            inj[bidx[f.bus]] += S[fid] * f.mva_base / sbase
        pf = solve_power_flow(case, injections=inj, enforce_q_limits=enforce_q_limits)
        change = 0.0
        for fid, f in farms.items():
            cls, values = models[fid]
            ctx = {"SnSb": f.mva_base / sbase, "fn": case.system.frequency_hz}
            try:
                op = cls.operating_point(values, ctx, complex(pf.V[bidx[f.bus]]), f.wind_speed, S[fid].imag)
            except InitializationError as exc:
                raise InitializationError(f"wind_farm {fid}: {exc}") from None
            change = max(change, abs(op["P"] - S[fid].real))
            S[fid] = complex(op["P"], S[fid].imag)
        if change < 1e-11:
            return pf, S
    return pf, S


def _checked_devices(case: Case):
    """The validated device tables, or a CaseError naming the case (and the variant applied)."""
    devices, problems = _validate_devices(case)
    if problems:
        raise CaseError(case_label(case.source, case.variant, case.variants), problems)
    return devices


def case_power_flow(case: Case, enforce_q_limits: bool = True) -> tuple[PowerFlowResult, dict[str, complex]]:
    """The power flow the simulator starts from, and each wind farm's output S (pu on the farm's base): a farm
    injects what its model gives at its wind speed, so a case with farms needs its device models (the
    network's power flow alone would leave the farms out and the swing machine carrying their power).
    ``enforce_q_limits=False`` ignores the generators' reactive limits (the simulator always keeps them)."""
    devices = _checked_devices(case)
    if case.wind_farm:
        return _wind_power_flow(case, devices, enforce_q_limits)
    return solve_power_flow(case, enforce_q_limits=enforce_q_limits), {}


def build_system(case: Case, pf: PowerFlowResult | None = None) -> System:
    """The simulator's system for a case: its devices validated and initialised at the power flow (``pf``,
    else solved here; a case with wind farms is always solved here, with the farms at their model's output,
    :func:`case_power_flow`)."""
    devices = _checked_devices(case)
    farm_power: dict[str, complex] = {}
    if case.wind_farm:
        if pf is not None:
            raise ValueError(f"case {case.system.name} has wind farms: their output follows from their model at "
                             f"the wind speed, so the system solves its own power flow (do not pass pf)")
        pf, farm_power = _wind_power_flow(case, devices)
    pf = pf or solve_power_flow(case)
    sbase = case.system.base_mva
    fn = case.system.frequency_hz
    bidx = case.bus_index()
    gens = {g.id: g for g in case.generator}
    farms = {f.id: f for f in case.wind_farm}

    instances: list[Instance] = []
    for gid, role, cls, values in devices:
        if role == "wind":
            instances.append(Instance(cls, gid, values, bus=bidx[farms[gid].bus], owner=""))
            continue
        instances.append(Instance(cls, gid + ROLE_SUFFIX[role], values, bus=bidx[gens[gid].bus], owner=gid))
    for k, ld in enumerate(case.load):
        g_i = bidx[ld.bus]
        values = {"P0": ld.p_mw / sbase, "Q0": ld.q_mvar / sbase, "V0": float(abs(pf.V[g_i])),
                  "pz": ld.p_zip.z, "pi": ld.p_zip.i, "pp": ld.p_zip.p,
                  "qz": ld.q_zip.z, "qi": ld.q_zip.i, "qp": ld.q_zip.p, "vthr": ld.v_threshold}
        instances.append(Instance(ZIPLOAD, ld.id or f"load{k + 1}@{ld.bus}", values, bus=g_i, owner=""))

    # states and outputs, instance by instance
    state_names: list[str] = []
    signal_names: list[str] = []
    for inst in instances:
        inst.state0 = len(state_names)
        state_names += [f"{inst.name}.{s}" for s in inst.model.states]
        inst.out0 = len(signal_names)
        signal_names += [f"{inst.name}.{o}" for o in inst.model.outputs]
    by_name = {inst.name: inst for inst in instances}
    role_of = {(inst.owner, inst.model.role): inst for inst in instances if inst.owner}
    driven, _ = _device_links(case, [d for d in devices if d[1] != "wind"])

    # inputs: an output of a sibling device, or a user slot of their own; a machine driven by another
    # generator's turbine (IEEEG1 syn2) takes its mechanical power from that governor's second output
    input_slots: dict[str, int] = {}
    for inst in instances:
        for inp, src in inst.model.sources(inst.values).items():
            sib = role_of.get((inst.owner, src[0])) if src else None
            if inst.model.role == "machine" and inp == "tm" and inst.owner in driven:
                inst.inputs[inp] = role_of[(driven[inst.owner][0], "governor")].output("tm2")
            elif sib is not None:
                inst.inputs[inp] = sib.output(src[1])
            else:
                slot = len(signal_names)
                name = f"{inst.name}.{inp}"
                signal_names.append(name)
                input_slots[name] = slot
                inst.inputs[inp] = slot

    # parameter and index tables
    rows: dict[str, list] = {t: [] for t in TABLES}
    idx: dict[str, list] = {t: [] for t in TABLES}
    members: dict[str, list[Instance]] = {t: [] for t in TABLES}
    coupled = {t: src for t, (src, _) in driven.items()}
    for inst in instances:
        table = inst.model.table
        ctx = device_context(case, inst, coupled)
        rows[table].append(inst.model.row(inst.values, ctx))
        idx[table].append([inst.state0, inst.out0, inst.bus] + [inst.inputs[i] for i in inst.model.inputs])
        members[table].append(inst)
    tables = {}
    for t, cls in TABLES.items():
        ncol = len(cls.columns())
        nidx = COL_IN + len(cls.inputs)
        P = np.array(rows[t], dtype=np.float64).reshape(-1, ncol)
        I = np.array(idx[t], dtype=np.int64).reshape(-1, nidx)
        tables[t] = (np.ascontiguousarray(P), np.ascontiguousarray(I))
    for t, insts in members.items():
        for r, inst in enumerate(insts):
            inst.row = r  # position in its table

    nb = len(case.bus)
    nx = len(state_names)
    branches = build_branches(case)
    y_shunt = shunt_admittance(case)
    y_devices = np.zeros(nb, dtype=complex)

    # initialise in role order so that each device finds what it needs already set
    x0 = np.zeros(nx)
    w0 = np.zeros(len(signal_names))
    inactive: set[int] = set()
    gen_pos = {g.id: k for k, g in enumerate(case.generator)}
    order = {"machine": 0, "pss": 1, "exciter": 2, "governor": 3, "load": 4, "wind": 5}
    for inst in sorted(instances, key=lambda i: order[i.model.role]):
        P = tables[inst.model.table][0]
        row = P[inst.row]
        V = complex(pf.V[inst.bus])
        S = 0j
        if inst.model.role == "machine":
            g = gens[inst.owner]
            k = gen_pos[inst.owner]
            S = complex(pf.gen_p[k], pf.gen_q[k]) * sbase / g.mva_base
            y_devices[inst.bus] += inst.model.norton_admittance(row)
        elif inst.model.role == "load":
            y_devices[inst.bus] += ZIPLOAD.impedance_admittance(row)
        elif inst.model.role == "wind":
            S = farm_power[inst.name]
            w0[inst.inputs["wind"]] = farms[inst.name].wind_speed
            y_devices[inst.bus] += inst.model.norton_admittance(row)
        try:
            inactive |= inst.model.initialize(inst, row, x0, w0, V, S)
        except (ValueError, ZeroDivisionError, FloatingPointError) as exc:
            raise InitializationError(f"{inst.name} ({inst.model.name}): cannot initialise: {exc}") from None

    clamps = _clamps(instances, tables)
    return System(case=case, pf=pf, instances=instances, by_name=by_name, tables=tables, nx=nx, nb=nb,
                  state_names=state_names, signal_names=signal_names, input_slots=input_slots,
                  inactive=np.array(sorted(inactive), dtype=np.int64), branches=branches,
                  y_shunt=y_shunt, y_devices=y_devices, x0=x0, w0=w0, V0=pf.V.astype(complex),
                  clamps=clamps, bus_ids=[b.id for b in case.bus], frequency_hz=fn, base_mva=sbase,
                  coupled=coupled)


def device_context(case: Case, inst: Instance, coupled: dict[str, str]) -> dict[str, float]:
    """The bases a device's derived constants use: its machine's (or farm's) rating on the system base,
    the frequency, and for a governor that also drives another generator (``coupled``: driven -> driver)
    the ratio of its machine's rating to that generator's."""
    gens = {g.id: g for g in case.generator}
    farms = {f.id: f for f in case.wind_farm}
    sbase = case.system.base_mva
    gen = gens.get(inst.owner)
    base = gen.mva_base if gen else (farms[inst.name].mva_base if inst.name in farms else sbase)
    ctx = {"SnSb": base / sbase, "fn": case.system.frequency_hz}
    if inst.model.role == "governor":
        for driven, driver in coupled.items():
            if driver == inst.owner:
                ctx["Sn1Sn2"] = base / gens[driven].mva_base
    return ctx


def _clamps(instances: list[Instance], tables) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States held within limits by non-windup limiters (clamped after each step): rows (state, scale
    slot or -1) and the limits; a model's ``limit_scale`` names the output its limits are multiplied by."""
    idx, lo, hi = [], [], []
    for inst in instances:
        limited = getattr(inst.model, "limited_states", {})
        scale = inst.model.limit_scales(inst.values)
        row = tables[inst.model.table][0][inst.row]
        for state, (lo_name, hi_name) in limited.items():
            idx.append((inst.state(state), inst.output(scale[state]) if state in scale else -1))
            lo.append(row[inst.model.col(lo_name)])
            hi.append(row[inst.model.col(hi_name)])
    return (np.array(idx, dtype=np.int64).reshape(-1, 2), np.array(lo, dtype=np.float64),
            np.array(hi, dtype=np.float64))
