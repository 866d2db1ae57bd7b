"""Time-domain simulation: events at exact times, a stepping interface, and recorded results.

    sim = Simulator(system, step=0.005)
    sim.add(BusFault(bus=8, t_on=1.0, t_off=1.1))
    res = sim.run(20.0)                  # or, for control in the loop:
    while sim.t < 20.0:
        sim.advance(sim.t + 0.02)
        sim.set("G1.exc.vaux", controller(sim.get("G1.omega")))

Default step: 5 ms (0.3 cycle at 60 Hz, a quarter cycle at 50 Hz). The trapezoidal rule's phase error
on a mode of frequency f is about (2 pi f h)^2 / 12: 1e-4 relative for the 1.1 Hz local modes.
Newton stops when the largest increment is below ``tol`` (1e-6 in pu/rad by default), or when the error
left after an increment, estimated from Newton's contraction rate, is (``rate_test``, on by default); a
quadratic predictor through the last three points makes one or two iterations per step the rule. Tighten ``tol``
for responses to disturbances much smaller than 1e-3 pu.

Adaptive step (opt-in): ``Simulator(system, step=0.005, max_step=0.08)`` lets the step grow by doublings
from ``step`` up to ``max_step`` in quiet stretches and fall back when the trapezoidal rule's local error
(estimated from the predictor-corrector difference, per state, pu/rad) exceeds ``step_tol`` (default
1e-5); after every event it starts again from ``step``. Results are then recorded at the step ends (a
non-uniform grid that keeps every event and every ``advance`` target exactly), not every ``step``: the
fixed step stays the default. Measured against a 1 ms run (10 s, bus fault; docs/benchmarks.md): npcc
898 steps instead of 2,000 with 0.43 % of the peak speed deviation instead of 0.13 %, EI_33 1,059 steps,
1.0 % instead of 0.33 % (at a fixed 1/30 s: 3.0 % and 12.4 %).

Nothing non-finite passes silently: ``set`` refuses NaN/inf, every recorded point is checked, and a
non-finite state or signal stops the run with :class:`~wadc.errors.SimulationDiverged` naming it.
Loss of synchronism: when a machine's rotor angle is more than ``max_angle_deg`` (default 180 deg, half a
pole pitch: the machine has slipped against the rest of the system) from the centre of inertia of its
island (angles weighted by M_i = 2 H_i S_i; one island unless a switching splits the network, named then in
``warnings``; a machine alone in its island is not checked), the run stops with :class:`~wadc.errors.LossOfSynchronism` (a
``SimulationDiverged``) carrying the results so far. ``max_angle_deg=None`` turns the check off.
Parameter changes are validated by the device model's own rules (as in the case file) and update the
constants derived from the parameter. Actions still pending when ``run`` ends (events after its end)
are not applied and are listed in ``warnings``.
"""

from __future__ import annotations

import errno
import math
import mmap
import sys
import threading

import numpy as np

from wadc.errors import LossOfSynchronism, SimulationDiverged
from wadc.sim import dae
from wadc.sim.events import Event
from wadc.sim.results import Results
from wadc.sim.system import System, device_context

#: Newton's convergence-rate test accepts an iterate when the error left, estimated from the contraction
#: rate, is below RATE_TOL * tol (wadc.sim.dae.integrate; 0 turns the test off). Measured (10-20 s, bus
#: faults): npcc 3,576 -> 2,040 iterations, ieee39 86 -> 62 Jacobian rebuilds, kundur_full's speed error
#: against ANDES at 1/480 s unchanged (0.44 % of the peak); RATE_TOL = 1 saves more on ieee39 (3,140
#: iterations) but moves that error to 0.59 %
RATE_TOL = 0.3
#: local-error tolerance of the adaptive step (``max_step``), per step, in the states' units (pu, rad)
STEP_TOL = 1e-5


class Simulator:
    """Time-domain simulation of a :class:`~wadc.sim.system.System` (the DAE by the trapezoidal rule with
    Newton, ``step`` s; adaptive up to ``max_step`` if given). Add events (:meth:`add`), then :meth:`run` to
    an end time, or step it with :meth:`advance`, :meth:`get` and :meth:`set` for control in the loop;
    :meth:`results` holds every recorded point. A run that diverges or loses synchronism (a machine more than
    ``max_angle_deg`` from its island's centre of inertia) raises with the time, the cause and the results so
    far; ``warnings`` lists what the run noticed (islands, events never applied)."""

    def __init__(self, system: System, step: float = 0.005, tol: float = 1e-6, max_iter: int = 12,
                 record: bool = True, max_angle_deg: float | None = 180.0, sparse: bool | None = None,
                 rate_test: bool = True, max_step: float | None = None, step_tol: float = STEP_TOL):
        if not (math.isfinite(step) and step > 0):
            raise ValueError(f"step must be a positive time in seconds, got {step}")
        if not (math.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a positive number, got {tol}")
        if max_step is not None and not (math.isfinite(max_step) and max_step >= step):
            raise ValueError(f"max_step must be a time in seconds not below step ({step} s), or None (fixed step), "
                             f"got {max_step}")
        if not (math.isfinite(step_tol) and step_tol > 0):
            raise ValueError(f"step_tol must be a positive number, got {step_tol}")
        if max_angle_deg is not None and not (math.isfinite(max_angle_deg) and max_angle_deg > 0):
            raise ValueError(f"max_angle_deg must be a positive angle in degrees or None, got {max_angle_deg}")
        self.system = system
        self.h = float(step)
        self.tol = tol
        self.max_iter = max_iter
        self.record = record
        self.t = 0.0
        self.z = system.z0()
        self.w = system.w0.copy()
        self._tables = dict(system.tables)     # parameter changes copy a table first: the system stays as built
        self.tabs = system.tabs()
        self._branch_on = system.branches.in_service.copy()
        # (first recorded row, branch status from then on): flows of open branches are zero
        self._branch_history: list[tuple[int, np.ndarray]] = [(0, self._branch_on.copy())]
        self._extra_shunt = np.zeros(system.nb, dtype=complex)
        self.Y = system.ybus_csr()
        n = system.n
        self.f0 = np.empty(n)
        # linear algebra: dense for small systems, sparse (pivot sequence chosen on demand) for large ones
        self.sparse = system.sparse if sparse is None else bool(sparse)
        # compiled for this case's device tables (a parameter change copies a table, never adds one)
        self._kernels = dae.kernels(self.tabs, self.sparse)
        self._lin = None if self.sparse else dae.dense_lin(n)
        # the sparse iteration matrix is built on the probed pattern of the Jacobian; the structural one
        # (dense generator blocks) is the fall-back when a step fails or a parameter changes
        self._pattern_kind = "probed"
        # [iteration matrix valid, its step size, predictor valid, contraction rate (-1: unknown), rate-test factor,
        #  largest step (adaptive when above step), local-error tolerance, current step, quiet steps]
        self.max_step = None if max_step is None or max_step == step else float(max_step)
        self._jac = np.array([0.0, 0.0, 0.0, -1.0, RATE_TOL if rate_test else 0.0,
                              self.max_step or 0.0, float(step_tol), self.h, 0.0])
        self._dz = np.zeros(2 * n)    # last two step increments, for the predictor
        self._info = np.zeros(dae.INFO_SIZE)
        self.stats = {"steps": 0, "jacobians": 0, "iterations": 0, "relaxed_steps": 0, "rejected_steps": 0}
        self._actions: list[tuple[float, str, callable]] = []
        self.log: list[tuple[float, str]] = []
        cidx, clo, chi = system.clamps
        self._clamp = (cidx, clo, chi)
        self._rec_t = np.empty(0)
        self._rec_z = np.empty((0, n))
        self._rec_w = np.empty((0, self.w.size))
        self._rec_pos = np.zeros(1, dtype=np.int64)
        self._name_cache: dict[str, tuple[str, int]] = {}
        self.warnings: list[str] = []
        self._values: dict[str, dict[str, float]] = {}    # device -> parameters after changes
        self._checked = 0                                 # recorded rows already checked
        self._bad_row = -1                                # the first recorded row not finite (-1: none)
        self.max_angle_deg = max_angle_deg
        self._delta, self._m, self._machines, self._gen_bus = _coi_weights(system)
        # the island of each machine (one at the start: the loader refuses islanded cases)
        self._island = np.zeros(self._delta.size, dtype=np.int64)
        self._coi_weights_one_island()
        self._resolve(record_point=True)

    # ---- events ------------------------------------------------------------------------------------
    def add(self, *events: Event) -> "Simulator":
        """Schedule events (:mod:`wadc.sim.events`), checked now against this system; applied at their exact
        times during :meth:`advance` / :meth:`run`."""
        for ev in events:
            for t, label, fn in ev.actions(self):
                t = float(t)        # an int or float32 time would reach the compiled integrator as another type
                if t < self.t - 1e-12:
                    raise ValueError(f"event '{label}' at t = {t} s is in the past (now {self.t} s)")
                self._actions.append((t, label, fn))
        self._actions.sort(key=lambda a: a[0])
        return self

    def add_shunt(self, bus_pos: int, y: complex) -> None:
        self._extra_shunt[bus_pos] += y
        self._rebuild_y()

    def set_branch(self, k: int, on: bool) -> None:
        self._branch_on[k] = on
        self._branch_history.append((int(self._rec_pos[0]), self._branch_on.copy()))
        self._rebuild_y()
        self._island_coi()

    def _island_coi(self) -> None:
        """A switching that splits the network into islands leaves no synchronising torque between them:
        each island's machines are then checked for loss of synchronism against the centre of inertia of
        their own island (a machine islanded alone drifts freely and is not checked), named in
        ``warnings``."""
        n = self._delta.size
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
        b, on, nb = self.system.branches, self._branch_on, self.system.nb
        graph = coo_matrix((np.ones(int(on.sum())), (b.f[on], b.t[on])), shape=(nb, nb))
        _, label = connected_components(graph, directed=False)
        dead = [self.system.bus_ids[k] for k in np.flatnonzero(~np.isin(label, label[self._gen_bus]))]
        if dead and n:
            note = (f"t = {self.t:g} s: bus(es) {', '.join(map(str, dead[:10]))}{' ...' if len(dead) > 10 else ''} "
                    f"cut off from every synchronous machine: de-energised, their loads and farms lost")
            if note not in self.warnings:
                self.warnings.append(note)
        if n < 2:
            return
        island = self._island = label[self._gen_bus]
        self._coi_weights_one_island()
        if np.unique(island).size > 1:
            groups = {}
            for name, i in zip(self._machines, island):
                groups.setdefault(int(i), []).append(name)
            note = (f"t = {self.t:g} s: the network is split into islands with machines "
                    f"{' | '.join(', '.join(g) for g in groups.values())}; loss of synchronism is checked within "
                    f"each island (a machine alone in its island is not checked)")
            if note not in self.warnings:
                self.warnings.append(note)

    def _coi_weights_one_island(self) -> None:
        """The centre of inertia's weights as one dot product while every machine is in one island (None
        otherwise): the per-call check of the last point (:meth:`_check_recorded`) without bincounts."""
        one = self._delta.size > 1 and bool((self._island == self._island[0]).all())
        self._coi_w = self._m / self._m.sum() if one else None

    def _coi_deviation(self, delta: np.ndarray) -> np.ndarray:
        """Rotor angles (last axis: machines) against the centre of inertia of each one's island; zero for a
        machine alone in its island."""
        isl, m = self._island, self._m
        mass = np.bincount(isl, m)
        coi = np.stack([np.bincount(isl, m * row) for row in np.atleast_2d(delta)]) / mass
        return (delta - coi[:, isl].reshape(delta.shape)) * (np.bincount(isl)[isl] > 1)

    def _rebuild_y(self) -> None:
        self.Y = self.system.ybus_csr(branch_on=self._branch_on, extra=self._extra_shunt)
        self._invalidate()

    def parameter_cell(self, device: str, param: str) -> tuple[np.ndarray, int, int]:
        inst = self.system.by_name.get(device)
        if inst is None:
            raise KeyError(f"no device '{device}'; devices: {', '.join(self.system.by_name)}")
        try:
            col = inst.model.col(param)
        except ValueError:
            raise KeyError(f"device '{device}' ({inst.model.name}) has no parameter '{param}'; "
                           f"parameters: {', '.join(inst.model.columns())}") from None
        return self._tables[inst.model.table][0], inst.row, col

    def check_parameter(self, device: str, param: str, value: float) -> dict[str, float]:
        """The device's parameters with ``param`` = value, checked by the model's own rules (ValueError)."""
        self.parameter_cell(device, param)
        inst = self.system.by_name[device]
        name = inst.model.aliases.get(param, param)
        if name not in inst.model.params:
            raise KeyError(f"'{param}' of device '{device}' ({inst.model.name}) is derived from its parameters; "
                           f"change one of: {', '.join(inst.model.params)}")
        current = self._values.get(device, inst.values)
        values, problems = inst.model.validate({**current, name: value}, f"parameter change of {device}")
        if problems:
            raise ValueError("; ".join(problems))
        return values

    def set_parameter(self, device: str, param: str, value: float) -> None:
        """Change a parameter, validated as in a case file; derived constants follow."""
        values = self.check_parameter(device, param, value)
        inst = self.system.by_name[device]
        table = inst.model.table
        if self._tables[table][0] is self.system.tables[table][0]:
            self._tables[table] = (self._tables[table][0].copy(), self._tables[table][1])
            self.tabs = tuple(self._tables[name] for name in dae.TABLE_ORDER)
        P, r, _ = self.parameter_cell(device, param)
        self._full_pattern()        # the probed pattern holds for the parameters it was probed with
        ctx = _device_context(self.system, inst)
        old = inst.model.canonical(self._values.get(device, inst.values), ctx)
        new = inst.model.canonical(values, ctx)
        y_old = _network_share(inst.model, P[r])
        for col, key in enumerate(inst.model.columns()):
            if new[key] != old[key]:
                P[r, col] = new[key]
        self._values[device] = values
        # a machine's Norton admittance or a load's impedance share lives in the network matrix: follow it
        y_new = _network_share(inst.model, P[r])
        if y_new != y_old:
            self.add_shunt(inst.bus, y_new - y_old)
        self._invalidate()

    def _invalidate(self) -> None:
        self._jac[0] = 0.0
        self._jac[2] = 0.0
        self._jac[7] = self.h        # an adaptive step starts again from the smallest after an event
        self._jac[8] = 0.0

    # ---- reading and setting ------------------------------------------------------------------------
    def input_slot(self, name: str) -> int:
        slot = self.system.input_slots.get(name)
        if slot is None:
            raise KeyError(f"'{name}' is not a settable input; inputs: {', '.join(self.system.input_slots)}")
        return slot

    def set(self, name: str, value: float) -> None:
        """Set an input (reference or auxiliary signal); takes effect from the current time on."""
        slot = self.system.input_slots.get(name)
        if slot is None:
            self.input_slot(name)
        if not math.isfinite(value):
            raise ValueError(f"cannot set '{name}' to {value}: inputs must be finite")
        self.w[slot] = value

    def _locate(self, name: str):
        hit = self._name_cache.get(name)
        if hit is None:
            hit = self._name_cache[name] = self.system.quantity(name)
        return hit

    def get(self, name: str) -> float:
        """Current value of a named quantity (:meth:`System.quantity`): a state, a signal, bus<ID>.v (pu),
        bus<ID>.angle (rad) or .angle_deg, a branch's from-end flow branch:<name>.p / .q (pu system base) or
        <name>.p_mw / .q_mvar."""
        q = self._locate(name)
        if q.kind == "w":
            return float(self.w[q.index])
        if q.kind == "z":
            return float(self.z[q.index])
        nx, nb = self.system.nx, self.system.nb
        i = q.index
        if q.kind.startswith("branch"):
            if not self._branch_on[i]:
                return 0.0
            br = self.system.branches
            V = self.z[nx:nx + nb] + 1j * self.z[nx + nb:nx + 2 * nb]
            f, t = br.f[i], br.t[i]
            sf = V[f] * np.conj(br.yff[i] * V[f] + br.yft[i] * V[t])
            return float(sf.real if q.kind == "branch_p" else sf.imag) * q.scale
        vr, vi = self.z[nx + i], self.z[nx + nb + i]
        return math.hypot(vr, vi) if q.kind == "bus_v" else math.atan2(vi, vr) * q.scale

    # ---- stepping -----------------------------------------------------------------------------------
    def _ensure_capacity(self, extra: int) -> None:
        p = int(self._rec_pos[0])
        need = p + extra
        if need > self._rec_t.size:
            cap = max(need, 2 * self._rec_t.size, 256)
            for attr in ("_rec_t", "_rec_z", "_rec_w"):
                old = getattr(self, attr)
                new = record_buffer((cap,) + old.shape[1:])
                new[:old.shape[0]] = old
                setattr(self, attr, new)
        if self.max_step is None:
            # the rows this call will write (a fixed step: exactly these), faulted in one call each, up to
            # POPULATE_MAX_BYTES: a long run that fails early must not pay for (and hold) its whole horizon
            # first; the rows beyond fault as they are written
            row = self._rec_z.itemsize * (self._rec_z.shape[1] + self._rec_w.shape[1])
            upto = min(need, p + max(1, POPULATE_MAX_BYTES // max(row, 1)))
            populate(self._rec_z[p:upto])
            populate(self._rec_w[p:upto])

    def _record_now(self) -> None:
        if not self.record:
            return
        self._ensure_capacity(1)
        p = self._rec_pos[0]
        self._rec_t[p] = self.t
        self._rec_z[p] = self.z
        self._rec_w[p] = self.w
        self._rec_pos[0] = p + 1
        if self._bad_row < 0 and not (np.isfinite(self.z).all() and np.isfinite(self.w).all()):
            self._bad_row = p

    def _pattern(self):
        s = self.system
        return s.probed_pattern() if self._pattern_kind == "probed" else s.jacobian_pattern()

    def _analyse(self, h: float) -> None:
        """(Sparse path) choose a pivot sequence on the iteration matrix at the current point."""
        s = self.system
        kind = self._pattern_kind
        if self._lin is None and h == 0.0 and self.t == 0.0 and kind in s._lu0:
            # every simulator of a system starts from the same point: reuse the first one's choice
            self._lin = dae.sparse_lin(self._pattern(), s._lu0[kind].fresh())
            return
        try:
            lu = self._kernels.analyse(self.z, s.nx, h, self.w, self.tabs, self.Y, self._pattern())
        except FloatingPointError as exc:         # a non-finite derivative: name its equation
            self._diverged(self.t, exc.args[0], np.inf)
        except RuntimeError:                       # SuperLU: exactly singular
            self._diverged(self.t, -1, np.inf)
        if self._lin is None and h == 0.0 and self.t == 0.0:
            s._lu0[kind] = lu.fresh()
        self._lin = dae.sparse_lin(self._pattern(), lu)
        self.stats["analyses"] = self.stats.get("analyses", 0) + 1

    def _full_pattern(self) -> bool:
        """Move to the structural pattern (a superset of every Jacobian the models can produce); False if
        already there."""
        if not self.sparse or self._pattern_kind == "structural":
            return False
        self._pattern_kind = "structural"
        self._lin = None
        self._invalidate()
        self.stats["pattern_fallbacks"] = self.stats.get("pattern_fallbacks", 0) + 1
        return True

    def _resolve(self, record_point: bool) -> None:
        z_start = self.z.copy()
        while True:
            fresh = False
            if self._lin is None:
                self._analyse(0.0)
                fresh = True
            while True:
                err = self._kernels.solve_algebraic(self.z, self.system.nx, self.w, self.tabs, self.Y, self._lin,
                                                    self.f0, 1e-10, 30)
                if err != -1.0 or fresh:
                    break
                self._analyse(0.0)
                fresh = True
            if err == -1.0:
                err = np.inf
            self._invalidate()
            if err < 1e-6:
                break
            if not self._full_pattern():
                self._diverged(self.t, int(np.argmax(np.abs(self.f0[self.system.nx:]))) + self.system.nx, err)
            self.z[:] = z_start               # and try again on the structural pattern
        if record_point:
            self._record_now()

    def _integrate(self, t_end: float) -> None:
        cidx, clo, chi = self._clamp
        info = self._info
        fresh_at = None
        while t_end > self.t + 1e-12:
            if self.record:
                self._ensure_capacity(int(math.ceil((t_end - self.t) / self.h - 1e-9)) + 1)
                # a long span is integrated CHECK_SPAN_S at a time (the record handed over ends there: the
                # kernel returns as with a full buffer, its steps unchanged), so that a loss of synchronism or a
                # non-finite row stops a 600 s run within that span of it instead of after all 600 s
                stop = min(self._rec_t.size, int(self._rec_pos[0]) + int(math.ceil(CHECK_SPAN_S / self.h)))
                rec_t, rec_z, rec_w = self._rec_t[:stop], self._rec_z[:stop], self._rec_w[:stop]
                pos = self._rec_pos
            else:
                rec_t, rec_z, rec_w, pos = _EMPTY_T, _EMPTY_Z, _EMPTY_Z, _NO_POS
            if self._lin is None:          # the pattern changed (fall-back): choose a pivot sequence for it
                self._analyse(self.h)
            info[:] = 0.0
            info[dae.INFO_NONFINITE] = -1.0
            self.t = self._kernels.integrate(
                self.t, t_end, self.h, self.z, self.f0, self._dz, self.system.nx, self.w, self.tabs, self.Y,
                self._lin, self._jac, cidx, clo, chi, self.tol, self.max_iter, rec_t, rec_z, rec_w, pos, info)
            if info[dae.INFO_NONFINITE] >= 0.0 and self._bad_row < 0:
                self._bad_row = int(info[dae.INFO_NONFINITE])
            self.stats["steps"] += int(info[dae.INFO_STEPS])
            self.stats["jacobians"] += int(info[dae.INFO_JAC])
            self.stats["iterations"] += int(info[dae.INFO_ITER])
            self.stats["relaxed_steps"] += int(info[dae.INFO_RELAXED])
            self.stats["rejected_steps"] += int(info[dae.INFO_REJECTED])
            self._check_recorded()
            if info[dae.INFO_STATUS] == dae.NEED_ANALYSIS:
                if fresh_at == self.t:      # a new pivot sequence did not help: the matrix is singular
                    self._diverged(self.t, -1, np.inf)
                fresh_at = self.t
                self._analyse(info[dae.INFO_RES])
                continue
            if info[dae.INFO_STATUS] == dae.DIVERGED:
                # the integrator left z at the last accepted point: retry on the structural pattern, in
                # case the probed one missed an entry this step needed
                if self._full_pattern():
                    self._resolve_f0()
                    continue
                self._diverged(info[dae.INFO_T], int(info[dae.INFO_WORST]), info[dae.INFO_RES])
            if info[dae.INFO_STATUS] == dae.OK:
                break

    def _resolve_f0(self) -> None:
        """[f; g] and the signals at the current point (the derivative the next step starts from)."""
        self.f0[:] = self.system.rhs(self.z, self.w, self.Y)

    def _check_recorded(self) -> None:
        """Non-finite values and loss of synchronism in the points computed since the last check."""
        if self.record:
            start, end = self._checked, int(self._rec_pos[0])
            if end <= start:
                return
            Z, W, T = self._rec_z[start:end], self._rec_w[start:end], self._rec_t[start:end]
            self._checked = end
            # every row was tested as it was written (dae.integrate's exponent test, _record_now): no second
            # pass over the record (2 ms of npcc's 10 s run, docs/benchmarks.md)
            k = self._bad_row - start if start <= self._bad_row < end else -1
        else:
            Z, W, T = self.z[None, :], self.w[None, :], np.array([self.t])
            # a non-finite entry makes its sum non-finite (a sum that merely overflows, values near 1e308, is
            # looked at and passes; np.errstate around it would add 2 us to every advance)
            k = -1
            if not (math.isfinite(Z.sum()) and math.isfinite(W.sum())):
                k = 0 if not (np.isfinite(Z).all() and np.isfinite(W).all()) else -1
        if k >= 0:
            bad_z = np.flatnonzero(~np.isfinite(Z[k]))
            where = (self.system.equation_name(int(bad_z[0])) if bad_z.size
                     else f"signal {self.system.signal_names[int(np.flatnonzero(~np.isfinite(W[k]))[0])]}")
            if self.record:        # keep the results up to the last finite point
                self._rec_pos[0] = start + k
                self._checked = start + k
                self._bad_row = -1
            raise SimulationDiverged(float(T[k]), f"{where} (not finite)", math.nan, results=self.results())
        if self.max_angle_deg is None or self._delta.size < 2:
            return
        # angles are unbounded states: a slipped machine stays beyond the limit, so the last point decides
        # and the first crossing is looked up only then (keeps the per-call cost of advance small)
        last = Z[-1, self._delta]
        limit = math.radians(self.max_angle_deg)
        if self._coi_w is not None and np.abs(last - self._coi_w @ last).max() < limit - 1e-9:
            # one island: the dot product differs from the bincounts below by rounding (1e-15 rad), far
            # inside the margin, so only a point near the limit is decided by the exact deviation. The
            # bincounts were 20 of the 26 us the check adds to every advance (kundur-textbook, stepped)
            return
        if np.abs(self._coi_deviation(last)).max() > limit:
            dev = self._coi_deviation(Z[:, self._delta])
            k = int(np.argmax(np.abs(dev).max(axis=1) > limit))
            j = int(np.argmax(np.abs(dev[k])))
            if self.record:        # the results end at the first point past the limit, as the run's report does
                self._rec_pos[0] = start + k + 1
                self._checked = start + k + 1
            raise LossOfSynchronism(float(T[k]), self._machines[j], math.degrees(dev[k, j]), self.max_angle_deg,
                                    results=self.results())

    def _diverged(self, t: float, worst: int, residual: float) -> None:
        eq = self.system.equation_name(worst)
        if worst >= 0 and not math.isfinite(residual):
            eq += " (not finite)"      # a NaN or inf residual or derivative, named where it appeared
        cut = [w for w in self.warnings if "cut off from every synchronous machine" in w]
        if cut:                        # a bus with nothing left connected makes the network singular
            eq += f"; {cut[-1]}"
        raise SimulationDiverged(float(t), eq, float(residual), results=self.results())

    def advance(self, t_target: float) -> None:
        """Integrate to t_target, applying every event due on the way at its exact time."""
        t_target = float(t_target)      # an int (run(10)) would select another, uncompiled integrator variant
        if not math.isfinite(t_target):
            raise ValueError(f"cannot advance to t = {t_target}: the target time must be finite")
        if t_target < self.t - 1e-9:
            raise ValueError(f"cannot advance to t = {t_target:g} s: the simulation is at t = {self.t:g} s already "
                             f"(time only moves forward; its results so far: results())")
        while self._actions and self._actions[0][0] <= t_target + 1e-12:
            t_ev = self._actions[0][0]
            self._integrate(t_ev)
            self.t = max(self.t, t_ev)
            while self._actions and self._actions[0][0] <= self.t + 1e-12:
                _, label, fn = self._actions.pop(0)
                fn(self)
                self.log.append((self.t, label))
            self._resolve(record_point=True)
        self._integrate(t_target)

    def run(self, t_end: float) -> Results:
        """Advance to ``t_end`` (s), note events left for after it in ``warnings``, return the results."""
        self.advance(t_end)
        self.note_pending()
        return self.results()

    def note_pending(self) -> list[str]:
        """Record in ``warnings`` (once each) the actions left for after the end of the run: never applied."""
        new = [f"'{label}' at t = {t:g} s is after the end of the run (t = {self.t:g} s): not applied"
               for t, label, _ in self._actions]
        self.warnings += [w for w in new if w not in self.warnings]
        return new

    def results(self) -> Results:
        """Every point recorded so far (two rows at an event time: before and after it)."""
        n = int(self._rec_pos[0])
        on = np.empty((n, self._branch_on.size), dtype=bool)
        for (start, mask), nxt in zip(self._branch_history, self._branch_history[1:] + [(n, None)]):
            on[start:nxt[0]] = mask
        return Results(self.system, _rows(self._rec_t, n), _rows(self._rec_z, n), _rows(self._rec_w, n),
                       list(self.log), branch_on=on)


def _coi_weights(system: System) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
    """Rotor-angle states of the synchronous machines, their COI weights M_i = 2 H_i S_i, names and bus
    positions."""
    idx, weights, names, buses = [], [], [], []
    gens = {g.id: g for g in system.case.generator}
    for inst in system.instances:
        if inst.model.role == "machine" and "delta" in inst.model.states and inst.name in gens:
            idx.append(inst.state("delta"))
            weights.append(2.0 * inst.values.get("H", 1.0) * gens[inst.name].mva_base)
            if not math.isfinite(weights[-1]):      # the loss-of-synchronism check would divide by it
                raise ValueError(f"machine {inst.name}: its inertia 2 H S = 2 x {inst.values.get('H')} s x "
                                 f"{gens[inst.name].mva_base} MVA is not a finite number")
            names.append(inst.name)
            buses.append(system.bus_position(gens[inst.name].bus))
    return (np.array(idx, dtype=np.int64), np.array(weights, dtype=float), names,
            np.array(buses, dtype=np.int64))


def _network_share(model, row: np.ndarray) -> complex:
    """What a device puts into the network admittance matrix (as build_system stamps it)."""
    if hasattr(model, "norton_admittance"):
        return complex(model.norton_admittance(row))
    if hasattr(model, "impedance_admittance"):
        return complex(model.impedance_admittance(row))
    return 0j


def _device_context(system: System, inst) -> dict[str, float]:
    """The bases a device's derived constants use (as build_system computes them)."""
    return device_context(system.case, inst, system.coupled)


#: arrays from this size on are allocated without numpy's request for huge pages (:func:`record_buffer`);
#: numpy makes it from 4 MiB on
RECORD_NOHUGE_BYTES = 1 << 22


def _numpy_madvise_switch():
    """numpy's switch of its MADV_HUGEPAGE request (``numpy._core.multiarray._set_madvise_hugepage``, in
    numpy's global-state documentation), or None where this numpy has none."""
    import importlib
    import warnings
    for where in ("numpy._core.multiarray", "numpy.core.multiarray"):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")          # numpy.core is a deprecated alias in numpy 2
                return getattr(importlib.import_module(where), "_set_madvise_hugepage")
        except (ImportError, AttributeError):
            continue
    return None


_MADVISE = _numpy_madvise_switch()
_MADVISE_LOCK = threading.Lock()


def record_buffer(shape: tuple[int, ...]) -> np.ndarray:
    """An uninitialised float64 array for recorded rows; from RECORD_NOHUGE_BYTES on, allocated without
    numpy's request for transparent huge pages.

    numpy advises huge pages (madvise MADV_HUGEPAGE) for every array of 4 MiB or more. Where the kernel
    then compacts memory synchronously (``/sys/kernel/mm/transparent_hugepage/defrag`` = madvise, the
    common default) and huge pages are scarce, the first write of each 2 MiB waits for the compaction: on
    this project's shared machine 38-66 ms of CPU for npcc's 26 MB record of 10 s, as long as integrating
    it, against a steady 9-10 ms on 4 KiB pages (4 ms when huge pages happen to be free). A record is
    written once, row by row, so huge pages buy it little; their stalls were the unexplained half of npcc's
    time in benchmarks/scale.py (docs/benchmarks.md). The allocation stays the C library's, so a process
    that runs many simulations reuses freed records as before."""
    if _MADVISE is None or math.prod(shape) * 8 < RECORD_NOHUGE_BYTES:
        return np.empty(shape)
    # numpy's switch is process-wide: another thread allocating meanwhile only goes without the advice too;
    # the lock keeps two records' save-and-restore from interleaving (which would leave the advice off)
    with _MADVISE_LOCK:
        previous = _MADVISE(False)
        try:
            return np.empty(shape)
        finally:
            _MADVISE(previous)


#: simulated seconds one integrator call records at most (of a longer span): how long a run goes on past a loss
#: of synchronism before it is checked. Spans up to this long are integrated in one call, as before (a new
#: call restarts an adaptive step's size and a halved step at h, so results of spans above it may differ)
CHECK_SPAN_S = 30.0
#: arrays from this size on are faulted in by one call before they are written (:func:`populate`)
POPULATE_MIN_BYTES = 1 << 18
#: at most this much of a record (z and w rows together) is faulted in ahead by one integrator call: npcc's
#: 10 s (26 MB) fits; a 600 s run that diverges at once held 167 MiB on Kundur before the cap
POPULATE_MAX_BYTES = 64 << 20
#: madvise's MADV_POPULATE_WRITE (Linux 5.14): the pages of a range faulted in, writable, contents kept
_MADV_POPULATE_WRITE = 23


def _madvise():
    """The C library's madvise (ctypes), or None where there is none (not Linux)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes
        fn = ctypes.CDLL(None, use_errno=True).madvise
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


_POPULATE: list = [_madvise]           # looked up at the first use (ctypes is not imported before)
_PAGE = mmap.PAGESIZE


def populate(a: np.ndarray) -> None:
    """Fault in the whole pages of C-contiguous ``a`` (from POPULATE_MIN_BYTES on) in one call, before they
    are written: madvise(MADV_POPULATE_WRITE), which keeps their contents.

    A record's first write of each 4 KiB page is a page fault, and on this project's machine (a virtual
    machine) a fault costs 2.5-16 us: npcc's 26 MB of 10 s, 6,340 pages, 17-100 ms, as long as integrating
    them or longer. One call does the same work without the 6,340 traps: 12 against 17 ms for npcc's record,
    alternating in one process (docs/benchmarks.md). A kernel without the advice (before 5.14, EINVAL) turns
    it off; the pages then fault as they are written, as before."""
    if a.nbytes < POPULATE_MIN_BYTES or _POPULATE[0] is None or not a.flags.c_contiguous:
        return
    if _POPULATE[0] is _madvise:
        _POPULATE[0] = _madvise()
        if _POPULATE[0] is None:
            return
    fn = _POPULATE[0]
    addr = a.__array_interface__["data"][0]
    lo = -(-addr // _PAGE) * _PAGE
    hi = (addr + a.nbytes) // _PAGE * _PAGE
    if hi > lo and fn(lo, hi - lo, _MADV_POPULATE_WRITE) != 0:
        import ctypes
        # a kernel without the advice (EINVAL) or a system without madvise (ENOSYS) never gains it: stop asking;
        # a transient failure (EAGAIN, ENOMEM) skips this call only and the pages fault as they are written
        if ctypes.get_errno() in (errno.EINVAL, errno.ENOSYS, errno.EPERM):
            _POPULATE[0] = None


def _rows(a: np.ndarray, n: int) -> np.ndarray:
    """A copy of the first n rows (allocated as :func:`record_buffer`, faulted in by one call)."""
    out = record_buffer((n,) + a.shape[1:])
    populate(out)
    out[...] = a[:n]
    return out


_EMPTY_T = np.empty(0)
_EMPTY_Z = np.empty((0, 0))
_NO_POS = np.zeros(1, dtype=np.int64)
