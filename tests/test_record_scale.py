"""The simulator's record at scale: large record buffers on pages that are never transparent huge pages
(numpy asks for them from 4 MiB on, and where they are scarce the first write waits for the kernel's
compaction: docs/benchmarks.md), with the same results as before."""

import sys
from pathlib import Path

import numpy as np
import pytest

import wadc.sim.simulator as simulator
from wadc.case.loader import load_case
from wadc.sim.events import BusFault
from wadc.sim.simulator import Simulator, record_buffer
from wadc.sim.system import build_system


def _vm_flags(a: np.ndarray) -> list[str]:
    """The VmFlags of the mapping holding the middle of array ``a`` (Linux /proc/self/smaps; numpy advises
    from the first page boundary on, so the first page is in a mapping of its own)."""
    addr = a.__array_interface__["data"][0] + a.nbytes // 2
    found = False
    with open("/proc/self/smaps") as fh:
        for line in fh:
            head = line.split()
            if "-" in head[0] and not line.startswith("VmFlags"):
                try:
                    lo, hi = (int(x, 16) for x in head[0].split("-"))
                except ValueError:
                    continue
                found = lo <= addr < hi
            elif found and line.startswith("VmFlags:"):
                return line.split()[1:]
    raise AssertionError("array's mapping not found in /proc/self/smaps")


@pytest.mark.skipif(not sys.platform.startswith("linux") or simulator._MADVISE is None
                    or not Path("/sys/kernel/mm/transparent_hugepage").exists(),
                    reason="huge-page advice is read from /proc (Linux, numpy with its madvise switch, THP)")
def test_large_record_buffers_are_not_advised_onto_huge_pages():
    # 40 MB: above the C library's largest mmap threshold, so a mapping of its own whatever ran before
    shape = (5000, 1000)
    control = np.empty(shape)
    control[::512] = 0.0
    if "hg" not in _vm_flags(control):
        pytest.skip("numpy does not advise huge pages here (NUMPY_MADVISE_HUGEPAGE=0?)")
    big = record_buffer(shape)
    assert big.shape == shape and big.dtype == np.float64 and big.flags.writeable and big.flags.c_contiguous
    assert "hg" not in _vm_flags(big)         # no MADV_HUGEPAGE
    big[...] = 1.5
    assert float(big.sum()) == 1.5 * 5_000_000
    assert simulator._MADVISE(True) is True   # numpy's switch is left as it was
    small = record_buffer((10, 7))
    assert small.shape == (10, 7)


def test_record_and_results_unchanged_on_the_large_buffers(monkeypatch):
    """kundur-textbook's record forced onto the buffers without huge pages: the same numbers as on numpy's,
    and results that are copies (a later advance or a write to them changes nothing else)."""
    system = build_system(load_case("kundur-textbook", variant="st1a-pss"))

    def run(threshold):
        monkeypatch.setattr(simulator, "RECORD_NOHUGE_BYTES", threshold)
        sim = Simulator(system, step=0.005)
        sim.add(BusFault(bus=8, t_on=1.0, t_off=1.1))
        res = sim.run(5.0)
        return sim, res

    sim_a, a = run(1)                         # every record buffer allocated without huge pages
    sim_b, b = run(1 << 62)                   # numpy's
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.Z, b.Z)
    np.testing.assert_array_equal(a.W, b.W)
    z_before = a.Z.copy()
    sim_a.advance(6.0)                        # the record grows (a new buffer) and goes on
    a.Z[:] = 0.0
    again = sim_a.results()
    np.testing.assert_array_equal(again.Z[:z_before.shape[0]], z_before)
    assert again.Z.shape[0] > z_before.shape[0]


def test_the_row_check_copies_bits_and_finds_only_non_finite_values():
    """dae._copy_finite, the test of each record row as the integrator writes it: an exact copy (signed zeros,
    NaN payloads), finite values near the largest float (whose sum overflows) pass, a NaN or an inf of
    either sign anywhere in the row does not."""
    from wadc.sim import dae
    src = np.array([0.0, -0.0, 1e308, 1e308, -1e308, 5e-324, -2.5, 1.0], dtype=float)
    dst = np.full(src.size, 7.0)
    assert dae._copy_finite(dst, src) is True
    assert dst.tobytes() == src.tobytes()
    payload = np.frombuffer(np.int64(0x7FF8000000000123).tobytes(), dtype=float)[0]
    for bad in (np.nan, np.inf, -np.inf, payload):
        for where in (0, 3, src.size - 1):
            row = src.copy()
            row[where] = bad
            out = np.zeros(row.size)
            assert dae._copy_finite(out, row) is False
            assert out.tobytes() == row.tobytes()


def test_a_non_finite_row_stops_the_run_at_its_time():
    """How the simulator acts on the integrator's flag of the first non-finite row it wrote
    (dae.INFO_NONFINITE, set here by a stand-in as the compiled integrator would) and on a non-finite point
    recorded from Python (after an event): the run stops at that row's time, with the results up to the row
    before it; rows that are finite, however large, do not. The row test itself is
    test_the_row_check_copies_bits_and_finds_only_non_finite_values above; that the compiled integrator raises the flag is not tested
    end to end here: a case cannot make a non-finite signal from finite unknowns without its Newton iteration
    diverging first (the diverged status, tests/test_bad_inputs.py)."""
    from types import SimpleNamespace

    from wadc.errors import SimulationDiverged
    from wadc.sim import dae
    system = build_system(load_case("kundur-textbook", variant="st1a-pss"))
    poison = {}

    def run(t_end):
        sim = Simulator(system, step=0.005)
        real = sim._kernels

        def integrate(*args):
            t = real.integrate(*args)
            rec_w, pos, info = args[-4], args[-2], args[-1]
            row = poison.get("row")
            if row is not None and row < pos[0] and info[dae.INFO_NONFINITE] < 0:
                rec_w[row, 0] = poison["value"]          # as if the kernel had computed it
                if not np.isfinite(poison["value"]):
                    info[dae.INFO_NONFINITE] = row
            return t
        sim._kernels = SimpleNamespace(**{k: getattr(real, k) for k in ("solve_algebraic", "analyse")},
                                       integrate=integrate)
        sim.advance(t_end)
        return sim

    poison.update(row=40, value=1e308)
    sim = run(0.5)
    assert int(sim._rec_pos[0]) == 101 and sim._checked == 101
    poison.update(row=40, value=np.nan)
    with pytest.raises(SimulationDiverged, match="not finite") as err:
        run(0.5)
    assert err.value.time == pytest.approx(0.2)            # row 40 at 5 ms (row 0: t = 0)
    assert err.value.results.t.size == 40 and err.value.results.t[-1] == pytest.approx(0.195)
    sim = Simulator(system, step=0.005)
    sim.advance(0.1)
    sim.w[0] = np.inf
    sim._record_now()                                      # as the point after an event is recorded
    with pytest.raises(SimulationDiverged, match="not finite") as err:
        sim._check_recorded()
    assert err.value.time == pytest.approx(0.1) and err.value.results.t.size == 21


def test_every_recorded_column_is_the_state_and_signals_of_its_step():
    """The record written inside the integrator, bit for bit in every column, against the simulator's own z
    and w after each step: the same run with a record buffer that has room for one row at a time, so that
    the integrator returns after every step (its buffer-full exit) and z and w are read from Python. Through
    a fault and its clearing (each point recorded twice, before and after the event)."""
    from types import SimpleNamespace
    system = build_system(load_case("kundur-textbook", variant="st1a-pss"))

    def simulator():
        sim = Simulator(system, step=0.005)
        sim.add(BusFault(bus=8, t_on=0.1, t_off=0.2))
        return sim
    res = simulator().run(0.5)
    sim = simulator()
    seen = [(sim.t, sim.z.copy(), sim.w.copy())]

    def one_row(extra):
        p = int(sim._rec_pos[0])
        for attr in ("_rec_t", "_rec_z", "_rec_w"):
            old = getattr(sim, attr)
            new = np.empty((p + 1,) + old.shape[1:])
            new[:p] = old[:p]
            setattr(sim, attr, new)
    real = sim._kernels

    def integrate(*args):
        t = real.integrate(*args)
        seen.append((t, args[3].copy(), args[7].copy()))       # z and w as the integrator left them
        return t
    sim._ensure_capacity = one_row
    sim._kernels = SimpleNamespace(solve_algebraic=real.solve_algebraic, analyse=real.analyse, integrate=integrate)
    orig_record_now = sim._record_now

    def record_now():
        orig_record_now()
        seen.append((sim.t, sim.z.copy(), sim.w.copy()))
    sim._record_now = record_now
    chunked = sim.run(0.5)
    assert chunked.Z.tobytes() == res.Z.tobytes() and chunked.W.tobytes() == res.W.tobytes()
    assert len(seen) == res.t.size == 103                  # 100 steps, the initial point, two events
    assert res.t.tobytes() == np.array([r[0] for r in seen]).tobytes()
    assert res.Z.tobytes() == np.array([r[1] for r in seen]).tobytes()
    assert res.W.tobytes() == np.array([r[2] for r in seen]).tobytes()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="madvise(MADV_POPULATE_WRITE) is Linux's")
def test_populate_faults_the_pages_in_and_keeps_their_contents():
    """simulator.populate: the rows about to be written faulted in by one call (then writing them faults
    no more), what they held kept; arrays below POPULATE_MIN_BYTES left alone."""
    import mmap
    import resource

    def fresh():
        # a mapping of its own, no page touched yet (the C library's allocation of a size it has freed before
        # may hand back memory already faulted in)
        m = mmap.mmap(-1, 1000 * 1200 * 8)
        if hasattr(mmap, "MADV_NOHUGEPAGE"):
            m.madvise(mmap.MADV_NOHUGEPAGE)   # 4 KiB pages whatever the host's THP setting (the counts below)
        return np.frombuffer(m, dtype=np.float64).reshape(1000, 1200)
    a = fresh()                                # 9.6 MB
    a[:10] = 3.25                              # the first rows written before (the call keeps them)
    simulator.populate(a[5:])
    if simulator._POPULATE[0] is None:
        pytest.skip("this kernel has no MADV_POPULATE_WRITE (Linux 5.14)")
    assert (a[:10] == 3.25).all()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    a[10:] = 1.0
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    assert faults < 10                         # of 2,344 pages written (without the call: one fault each)
    b = fresh()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    b[...] = 1.0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before > 2000   # the control: faults as written
    small = np.empty(100)
    simulator.populate(small)                  # below the threshold: nothing to do, nothing fails


def test_a_long_run_faults_in_at_most_the_cap_ahead(monkeypatch):
    """The rows an integrator call will write are faulted in ahead only up to POPULATE_MAX_BYTES (z and w rows
    together): a long run that fails early must not first commit its whole horizon (the audit: 167 MiB for
    600 s of Kundur that diverged at once). Without the cap the first call asks for all 400 rows."""
    system = build_system(load_case("kundur-textbook", variant="st1a-pss"))
    sim = Simulator(system, step=0.005)
    row = 8 * (sim._rec_z.shape[1] + sim._rec_w.shape[1])
    monkeypatch.setattr(simulator, "POPULATE_MAX_BYTES", 50 * row)
    asked = []
    monkeypatch.setattr(simulator, "populate", lambda a: asked.append(a.shape[0]))
    sim.advance(2.0)
    assert asked and max(asked) <= 50
    assert sim.results().t.size == 401            # every row still recorded, the rest faulted as written

