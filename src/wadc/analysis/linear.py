"""Small-signal analysis: linearisation, eigenvalues, participation factors, mode shapes, B and C.

The DAE ``dx/dt = f(x, y, u), 0 = g(x, y, u)`` is linearised at the operating point by central
differences (step 1e-6 scaled to each variable; the truncation error is O(1e-12) on these smooth models)
and reduced to ``A = fx - fy gy^-1 gx``, ``B = fu - fy gy^-1 gu``; outputs ``c(x, y, u)`` give
``C = cx - cy gy^-1 gx`` and ``D = cu - cy gy^-1 gu``. States without dynamics (zero time constants) are
left out of A.

Participation factors follow Kundur (Sec. 12.3): p_ki = phi_ki psi_ik with right and left eigenvectors
Phi, Psi = Phi^-1, normalised so that the factors of each mode sum to 1 in magnitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from threadpoolctl import threadpool_limits

from wadc.sim.system import System


@dataclass
class Mode:
    """One eigenvalue of the linearised system with its normalised participation factors (state -> |p|,
    largest first) and its right eigenvector (``shape``, for mode shapes)."""
    eigenvalue: complex
    participation: dict[str, float]   # state -> normalised |p|, largest first
    shape: dict[str, complex] = field(default_factory=dict)  # right eigenvector, normalised

    @property
    def frequency_hz(self) -> float:
        return abs(self.eigenvalue.imag) / (2 * math.pi)

    @property
    def damping_ratio(self) -> float:
        s = self.eigenvalue
        mag = abs(s)
        return -s.real / mag if mag > 0 else 1.0

    def dominant(self, n: int = 5) -> list[tuple[str, float]]:
        return list(self.participation.items())[:n]

    def to_dict(self, n_dominant: int = 5) -> dict:
        speeds = {k: v for k, v in self.shape.items() if k.endswith((".omega", ".omega_r"))}
        peak = max((abs(v) for v in speeds.values()), default=0.0) or 1.0
        return {"real": self.eigenvalue.real, "imag": self.eigenvalue.imag,
                "frequency_hz": self.frequency_hz, "damping_ratio": self.damping_ratio,
                "dominant_states": [{"state": k, "participation": v} for k, v in self.dominant(n_dominant)],
                "speed_mode_shape": [{"state": k, "magnitude": abs(v) / peak,
                                      "angle_deg": math.degrees(np.angle(v))} for k, v in sorted(speeds.items())]}


@dataclass
class LinearModel:
    """dx/dt = A x + B u, y = C x + D u about an operating point, the algebraic network eliminated; rows
    and columns named by ``states``, ``inputs`` and ``outputs`` (:func:`linearize`)."""
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    states: list[str]
    inputs: list[str]
    outputs: list[str]

    def eigenvalues(self) -> np.ndarray:
        """The eigenvalues of A (1/s), unordered."""
        return np.linalg.eigvals(self.A)

    def modes(self) -> list[Mode]:
        """Every eigenvalue with its participation factors and mode shape, one per complex pair."""
        return modes_of(self.A, self.states)

    def transfer(self, s: complex | np.ndarray, out: int = 0, inp: int = 0):
        """G(s) = C (sI - A)^-1 B + D for one output/input pair."""
        s_arr = np.atleast_1d(np.asarray(s, dtype=complex))
        n = self.A.shape[0]
        g = np.array([self.C[out] @ np.linalg.solve(sk * np.eye(n) - self.A, self.B[:, inp]) + self.D[out, inp]
                      for sk in s_arr])
        return g if np.ndim(s) else g[0]

    def residues(self, out: int = 0, inp: int = 0) -> list[tuple[complex, complex]]:
        """(eigenvalue, residue) pairs of the transfer function from input ``inp`` to output ``out``."""
        lam, R = np.linalg.eig(self.A)
        L = np.linalg.inv(R)
        res = (self.C[out] @ R) * (L @ self.B[:, inp])
        return list(zip(lam, res))


def _one_blas_thread(fn):
    """Run fn with one BLAS thread. The matrices here (up to ~1,000 states) are too small for threads to
    pay on a shared machine: with two busy cores, GB's linearisation took 43 s threaded and 3.5 s not."""
    import functools

    @functools.wraps(fn)
    def run(*args, **kwargs):
        with threadpool_limits(1, user_api="blas"):
            return fn(*args, **kwargs)
    return run


def _steps(v: np.ndarray) -> np.ndarray:
    return 1e-6 * np.maximum(1.0, np.abs(v))


def sparse_jacobian(system: System, z: np.ndarray | None = None, w: np.ndarray | None = None,
                    Y: tuple | None = None) -> sp.csc_matrix:
    """Central-difference Jacobian of [f; g] with respect to z = [x, Re V, Im V], sparse.

    Columns that share no row of the structural pattern are perturbed together (one pair of residual
    evaluations per colour): each entry gets exactly the two evaluations it would get column by column.
    """
    z = system.z0() if z is None else z
    w = system.w0 if w is None else w
    Y = system.ybus_csr() if Y is None else Y
    pat = system.jacobian_pattern()
    d = _steps(z)
    vals = np.empty(pat.nnz)
    for c in range(pat.ncolours):
        cols = pat.corder[pat.cptr[c]:pat.cptr[c + 1]]
        zp, zm = z.copy(), z.copy()
        zp[cols] += d[cols]
        zm[cols] -= d[cols]
        fp, fm = system.rhs(zp, w.copy(), Y), system.rhs(zm, w.copy(), Y)
        for j in cols:
            sl = slice(pat.jp[j], pat.jp[j + 1])
            rows = pat.ji[sl]
            vals[sl] = (fp[rows] - fm[rows]) / (2 * d[j])
    return sp.csc_matrix((vals, pat.ji, pat.jp), shape=(pat.n, pat.n))


def dae_jacobian(system: System, z: np.ndarray | None = None, w: np.ndarray | None = None,
                 Y: tuple | None = None) -> np.ndarray:
    """:func:`sparse_jacobian` as a dense array."""
    return sparse_jacobian(system, z, w, Y).toarray()


def _output_fn(system: System, spec: str):
    """A function (z, w) -> value for an output name (:meth:`System.quantity`: a state, a signal, bus<ID>.v,
    bus<ID>.angle (rad), branch:<name>.p / .q (pu), their unit forms); 'A - B' for differences."""
    if " - " in spec:
        a, b = spec.split(" - ", 1)
        fa, fb = _output_fn(system, a.strip()), _output_fn(system, b.strip())
        return lambda z, w: fa(z, w) - fb(z, w)
    nx, nb = system.nx, system.nb
    q = system.quantity(spec)
    k, scale = q.index, q.scale
    if q.kind == "z":
        return lambda z, w: z[k]
    if q.kind == "w":
        return lambda z, w: w[k]
    if q.kind == "bus_v":
        return lambda z, w: math.hypot(z[nx + k], z[nx + nb + k])
    if q.kind == "bus_angle":
        return lambda z, w: math.atan2(z[nx + nb + k], z[nx + k]) * scale
    br = system.branches

    def flow(z, w):
        V = z[nx:nx + nb] + 1j * z[nx + nb:]
        sf, _ = br.flows(V)
        return (sf[k].real if q.kind == "branch_p" else sf[k].imag) * scale
    return flow


@_one_blas_thread
def linearize(system: System, inputs: list[str] = (), outputs: list[str] = (),
              z: np.ndarray | None = None, w: np.ndarray | None = None) -> LinearModel:
    """Linear model at (z, w), by default the initial operating point."""
    z = system.z0() if z is None else z
    w = system.w0.copy() if w is None else w
    Y = system.ybus_csr()
    nx = system.nx
    J = sparse_jacobian(system, z, w, Y)
    active = np.setdiff1d(np.arange(nx), system.inactive)
    fx, fy = J[:nx, :nx].toarray(), J[:nx, nx:]
    gx, gy = J[nx:, :nx].toarray(), splu(J[nx:, nx:].tocsc())

    for name in inputs:
        if name not in system.input_slots:
            raise KeyError(f"unknown input '{name}'; settable inputs: {', '.join(system.input_slots)}")
    slots = [system.input_slots[name] for name in inputs]
    fu = np.zeros((nx, len(slots)))
    gu = np.zeros((system.n - nx, len(slots)))
    for j, slot in enumerate(slots):
        d = 1e-6 * max(1.0, abs(w[slot]))
        wp, wm = w.copy(), w.copy()
        wp[slot] += d
        wm[slot] -= d
        col = (system.rhs(z, wp, Y) - system.rhs(z, wm, Y)) / (2 * d)
        fu[:, j], gu[:, j] = col[:nx], col[nx:]

    gy_inv_gx = gy.solve(gx)
    gy_inv_gu = gy.solve(gu) if slots else gu
    A = fx - fy @ gy_inv_gx
    B = fu - fy @ gy_inv_gu

    fns = [_output_fn(system, o) for o in outputs]
    C = np.zeros((len(fns), system.n))
    Du = np.zeros((len(fns), len(slots)))
    dz = _steps(z)
    for i, fn in enumerate(fns):
        for j in range(system.n):
            zp, zm = z.copy(), z.copy()
            zp[j] += dz[j]
            zm[j] -= dz[j]
            wp, wm = w.copy(), w.copy()
            system.rhs(zp, wp, Y)
            system.rhs(zm, wm, Y)
            C[i, j] = (fn(zp, wp) - fn(zm, wm)) / (2 * dz[j])
        for j, slot in enumerate(slots):
            d = 1e-6 * max(1.0, abs(w[slot]))
            wp, wm = w.copy(), w.copy()
            wp[slot] += d
            wm[slot] -= d
            system.rhs(z, wp, Y)
            system.rhs(z, wm, Y)
            Du[i, j] = (fn(z, wp) - fn(z, wm)) / (2 * d)
    cx, cy = C[:, :nx], C[:, nx:]
    Cr = cx - cy @ gy_inv_gx
    Dr = Du - cy @ gy_inv_gu

    return LinearModel(A=A[np.ix_(active, active)], B=B[active], C=Cr[:, active], D=Dr,
                       states=[system.state_names[i] for i in active], inputs=list(inputs),
                       outputs=list(outputs))


@_one_blas_thread
def modes_of(A: np.ndarray, states: list[str]) -> list[Mode]:
    """All modes of A (one per complex pair, upper half-plane kept), sorted by frequency."""
    lam, R = np.linalg.eig(A)
    L = np.linalg.inv(R)
    out = []
    for k, s in enumerate(lam):
        if s.imag < 0:
            continue
        p = R[:, k] * L[k, :]
        mag = np.abs(p)
        mag = mag / mag.sum() if mag.sum() > 0 else mag
        order = np.argsort(-mag)
        part = {states[i]: float(mag[i]) for i in order}
        v = R[:, k]
        ref = v[np.argmax(np.abs(v))]
        shape = {states[i]: complex(v[i] / ref) for i in order}
        out.append(Mode(complex(s), part, shape))
    out.sort(key=lambda m: (m.frequency_hz, m.eigenvalue.real))
    return out


def electromechanical_modes(modes: list[Mode], fmin: float = 0.1, fmax: float = 3.0,
                            threshold: float = 0.2) -> list[Mode]:
    """Oscillatory modes in the electromechanical band whose participation is mostly rotor speed/angle."""
    out = []
    for m in modes:
        if not fmin <= m.frequency_hz <= fmax:
            continue
        mech = sum(v for k, v in m.participation.items() if k.endswith((".omega", ".delta")))
        if mech >= threshold:
            out.append(m)
    return out


def _descriptor(system: System, J: sp.csc_matrix, active: np.ndarray):
    """Blocks of the linearised DAE restricted to active states: (fx, fy, gx, gy), sparse."""
    nx = system.nx
    J = J.tocsr()
    rows_x = J[active]
    fx = rows_x[:, active]
    fy = rows_x[:, nx:]
    g = J[nx:]
    return fx.tocsc(), fy.tocsc(), g[:, active].tocsc(), g[:, nx:].tocsc()


@_one_blas_thread
def search_modes(system: System, fmin: float = 0.1, fmax: float = 2.5, zeta_max: float = 0.3,
                 shifts: int | None = None, per_shift: int | None = None,
                 z: np.ndarray | None = None, w: np.ndarray | None = None, max_shifts: int = 400) -> list[Mode]:
    """Oscillatory modes with fmin <= f <= fmax and damping ratio below ``zeta_max``, found by sparse
    shift-and-invert Arnoldi on the DAE without forming A.

    For a shift s, (A - s I)^-1 v is the x-part of the sparse solve
    [[fx - s I, fy], [gx, gy]] [u; y] = [v; 0]  (A = fx - fy gy^-1 gx is never built), so each shift costs
    one sparse LU; ARPACK then returns the eigenvalues nearest s, so every eigenvalue of the disk around s
    out to the farthest of them. Shifts start spread over the band on the imaginary axis (default: one per
    0.25 Hz, with enough eigenvalues per shift for a mode per machine); where the disks found so far leave
    part of the searched region uncovered (where modes crowd, the disks are small), a shift is added at the
    uncovered point deepest outside them, until the region is covered: the band, real parts from the
    damping limit to 0 (or the right-most eigenvalue found), on a grid, each point by a margin of the grid
    spacing, so that no eigenvalue between the points escapes. At most ``max_shifts`` (a warning if the
    region is then still uncovered).
    Left eigenvectors come from two steps of inverse iteration on the transposed pencil at each mode, for
    participation factors (normalised as :func:`modes_of`) and mode shapes (right eigenvectors).
    Use :meth:`LinearModel.modes` (dense, all modes) for small systems; this is for large ones.
    """
    z = system.z0() if z is None else z
    w = system.w0.copy() if w is None else w
    active = np.setdiff1d(np.arange(system.nx), system.inactive)
    fx, fy, gx, gy = _descriptor(system, sparse_jacobian(system, z, w), active)
    return _search(system, fx, fy, gx, gy, active, fmin, fmax, zeta_max, shifts, per_shift, max_shifts)


def _uncovered(disks: list[tuple[complex, float]], grid: np.ndarray, margin: np.ndarray) -> tuple[int, float]:
    """The grid point deepest outside every disk shrunk by its ``margin``, and how deep (<= 0: all covered)."""
    depth = np.full(grid.size, np.inf)
    for c, r in disks:
        np.minimum(depth, np.abs(grid - c) - (r - margin), out=depth)
    k = int(np.argmax(depth))
    return k, float(depth[k])


def _search(system, fx, fy, gx, gy, active, fmin, fmax, zeta_max, shifts, per_shift, max_shifts) -> list[Mode]:
    from scipy.sparse.linalg import LinearOperator, eigs

    na, ny = active.size, gy.shape[0]
    eye = sp.identity(na, format="csc")
    states = [system.state_names[i] for i in active]

    def pencil(s: complex) -> sp.csc_matrix:
        return sp.bmat([[fx - s * eye, fy], [gx, gy]], format="csc").astype(complex)

    n_mach = sum(1 for inst in system.instances if inst.model.role == "machine")
    # ARPACK's cost grows with the square of the eigenvalues wanted per shift: many shifts, few each
    shifts = shifts or max(2, int(math.ceil((fmax - fmin) / 0.25)), int(math.ceil(n_mach / 8)))
    per_shift = per_shift or min(na - 2, int(math.ceil(2.0 * n_mach / shifts)) + 8)
    found: list[complex] = []
    vecs: list[np.ndarray] = []
    disks: list[tuple[complex, float]] = []

    def at(s: complex, per_shift: int = per_shift) -> float:
        lu = splu(pencil(s))

        def op(v, lu=lu):
            return lu.solve(np.concatenate([np.asarray(v, dtype=complex).ravel(), np.zeros(ny, dtype=complex)]))[:na]
        nu, U = eigs(LinearOperator((na, na), matvec=op, dtype=complex), k=per_shift, which="LM",
                     ncv=min(na, 2 * per_shift + 16), tol=1e-12)
        lams = s + 1.0 / nu
        # every eigenvalue nearer to s than the farthest returned was returned (shift-and-invert: the
        # largest |nu| are the nearest); a little less, for the last one's convergence tolerance
        disks.append((s, float(np.abs(lams - s).max()) * (1.0 - 1e-6)))
        for k in range(nu.size):
            lam = lams[k]
            if lam.imag <= 0 or any(abs(lam - o) <= 1e-6 * max(1.0, abs(lam)) for o in found):
                continue
            found.append(lam)
            vecs.append(U[:, k])
        return disks[-1][1]

    for f in np.linspace(fmin, fmax, shifts):
        at(2j * math.pi * f)
    # the region every wanted mode lies in: omega over the band, real part from the damping limit
    # (sigma = -zeta omega / sqrt(1 - zeta^2)) to 0, or to the right-most eigenvalue found if one is unstable
    tilt = zeta_max / math.sqrt(1.0 - zeta_max ** 2) if zeta_max < 1.0 else 10.0
    om = np.linspace(2 * math.pi * fmin, 2 * math.pi * fmax, 1200)
    right = max([0.0] + [lam.real for lam in found if 2 * math.pi * fmin <= lam.imag <= 2 * math.pi * fmax])
    frac = np.linspace(0.0, 1.0, 97)
    width = right + tilt * om
    grid = (width[:, None] * frac[None, :] - tilt * om[:, None] + 1j * om[:, None]).ravel()
    # every point of the region is within half a diagonal of a grid point: a point covered with that margin
    # leaves no gap between the points
    spacing = np.repeat(0.5 * np.hypot(om[1] - om[0], width * (frac[1] - frac[0])), frac.size)
    while True:
        k, depth = _uncovered(disks, grid, spacing)
        if depth <= 0.0:
            break
        if len(disks) >= max_shifts:
            import warnings
            warnings.warn(f"search_modes: the region of {fmin}-{fmax} Hz with damping below {zeta_max} is not "
                          f"covered after {len(disks)} shifts (near {grid[k].imag / (2 * math.pi):.3f} Hz): "
                          f"modes may be missing; raise max_shifts or per_shift", RuntimeWarning, stacklevel=3)
            break
        # where the eigenvalues crowd so that the nearest per_shift do not reach past the grid's margin,
        # more of them at that shift
        kk = per_shift
        while at(complex(grid[k]), kk) <= spacing[k] and kk < na - 2:
            kk = min(2 * kk, na - 2)
    out = []
    for lam, phi in zip(found, vecs):
        m = Mode(complex(lam), {}, {})
        if not (fmin <= m.frequency_hz <= fmax and m.damping_ratio < zeta_max):
            continue
        luT = splu(pencil(lam * (1 + 1e-9) + 1e-12).T.tocsc())
        psi = np.ones(na, dtype=complex)
        for _ in range(2):
            psi = luT.solve(np.concatenate([psi, np.zeros(ny, dtype=complex)]))[:na]
            psi /= np.linalg.norm(psi)
        # the left vector of A solves (A - lam I)^T psi = 0: p_k = phi_k psi_k / (psi . phi)
        p = np.abs(phi * psi)
        p = p / p.sum() if p.sum() > 0 else p
        order = np.argsort(-p)
        ref = phi[np.argmax(np.abs(phi))]
        m.participation = {states[i]: float(p[i]) for i in order}
        m.shape = {states[i]: complex(phi[i] / ref) for i in order}
        out.append(m)
    out.sort(key=lambda m: (m.frequency_hz, m.eigenvalue.real))
    return out
