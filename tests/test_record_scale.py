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


@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_the_record_check_finds_non_finite_rows_and_no_false_one():
    """The check of new rows sums them (no temporaries of the record's size): finite values whose sum
    overflows are no alarm, a NaN or an inf is, named with its time."""
    from wadc.errors import SimulationDiverged
    system = build_system(load_case("kundur-textbook", variant="st1a-pss"))
    sim = Simulator(system, step=0.005)
    sim.advance(0.1)
    n = int(sim._rec_pos[0])
    sim._checked = n - 3
    sim._rec_w[n - 2, :2] = 1e308                 # sums to inf, every value finite
    sim._check_recorded()
    assert sim._checked == n
    for bad in (np.nan, np.inf):
        sim._checked = n - 3
        sim._rec_w[n - 2, 0] = bad
        with pytest.raises(SimulationDiverged, match="not finite") as err:
            sim._check_recorded()
        assert err.value.time == pytest.approx(sim._rec_t[n - 2])
        sim._rec_pos[0] = n
        sim._rec_w[n - 2, 0] = 0.0
