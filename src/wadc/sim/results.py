"""Simulation results as named time series, saved as a file pandas opens (Parquet or CSV).

Saved columns: ``t`` (s; at an event time two rows share it, before and after the event), every state
(``G1.omega`` pu, ``G1.delta`` rad), every signal (a machine's ``G1.Pe``, ``G1.Qe`` in pu on its own
``mva_base``; a load's ``L7.P``, ``L7.Q`` and a farm's ``WF.P`` on the system / farm base as the model's
docstring says; ``G1.exc.efd`` pu), bus voltage magnitude and angle (``bus7.v`` pu, ``bus7.angle_deg``), and
the from-end flow of every branch in MW / Mvar (``L7-8a.p_mw``, ``L7-8a.q_mvar``). In memory
(:class:`Results`, ``res["bus7.angle_deg"]``) the same names; the simulator's own ``get`` / ``set`` take
its variable names (``bus7.angle`` in rad, ``branch:L7-8a.p`` in pu on the system base).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def umask_mode(base: int = 0o666) -> int:
    """``base`` as the user's umask would cut it (mkstemp/mkdtemp ignore the umask: 0600/0700)."""
    mask = os.umask(0)
    os.umask(mask)
    return base & ~mask


# pyarrow.parquet.write_table's defaults (pyarrow 26), for its writer without pyarrow.parquet, whose import
# of pyarrow.fs costs a warm `wadc simulate` a tenth of its time (docs/benchmarks.md)
_PARQUET_OPTIONS = dict(version="2.6", use_dictionary=True, compression="snappy", write_statistics=True,
                        use_deprecated_int96_timestamps=False, compression_level=None, use_byte_stream_split=False,
                        column_encoding=None, writer_engine_version="V2", data_page_version="1.0",
                        use_compliant_nested_type=True, encryption_properties=None, write_batch_size=None,
                        dictionary_pagesize_limit=None, store_schema=True, write_page_index=False,
                        write_page_checksum=False, sorting_columns=None, store_decimal_as_integer=False,
                        write_time_adjusted_to_utc=False, max_rows_per_page=None, bloom_filter_options=None,
                        use_content_defined_chunking=False)
#: what write_table passes on top of those, by pyarrow's major version (each checked byte for byte by
#: tests/test_startup.py); a newer major than these, whose defaults nobody here has compared, writes through
#: pyarrow.parquet (pyarrow 27 added min_compression_savings and moved data_page_version to 2.0: the bytes differed)
_PARQUET_SINCE = {27: dict(data_page_version="2.0", min_compression_savings=0.01)}


def write_parquet(table, path) -> None:
    """``pyarrow.parquet.write_table(table, path)``, the same bytes, through pyarrow's writer class itself; a
    pyarrow whose writer takes other options goes through pyarrow.parquet."""
    import pyarrow as pa
    try:
        from pyarrow import _parquet      # private: another pyarrow may have moved it
        writer_class = _parquet.ParquetWriter
    except (ImportError, AttributeError):
        writer_class = None
    try:
        major = int(pa.__version__.split(".")[0])
    except ValueError:
        major = None
    if major is None or major > max(_PARQUET_SINCE):
        writer_class = None
    if writer_class is not None:
        options = dict(_PARQUET_OPTIONS)
        for since, extra in _PARQUET_SINCE.items():
            if major >= since:
                options.update(extra)
        try:
            with pa.OSFile(str(path), "wb") as sink:
                writer = writer_class(sink, table.schema, **options)
                writer.write_table(table, row_group_size=None)
                writer.close()
            return
        except TypeError:                # another pyarrow's options
            pass
    import pyarrow.parquet as pq
    pq.write_table(table, path)


def atomic_write(path: str | Path, write) -> Path:
    """Write through a temporary file in the same folder and rename it into place (mode per umask)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, umask_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


class Results:
    """A run's record: times ``t``, states ``Z``, signals ``W``, the events applied, the branches in service.
    ``results[name]`` gives any quantity by name (states, signals, bus<ID>.v, bus<ID>.angle_deg,
    <branch>.p_mw / .q_mvar, and the forms :meth:`System.quantity` takes); :meth:`to_pandas` a DataFrame
    indexed by ``t``; :meth:`save` a Parquet or CSV file."""

    def __init__(self, system, t: np.ndarray, Z: np.ndarray, W: np.ndarray, events: list[tuple[float, str]],
                 branch_on: np.ndarray | None = None):
        self.system = system
        self.branch_on = branch_on if branch_on is not None else np.broadcast_to(
            system.branches.in_service, (t.size, system.branches.in_service.size))
        self.t = t
        self.Z = Z
        self.W = W
        self.events = events
        self._cols = None

    def __len__(self) -> int:
        return self.t.size

    @property
    def V(self) -> np.ndarray:
        """Complex bus voltages, shape (time, bus)."""
        nx, nb = self.system.nx, self.system.nb
        return self.Z[:, nx:nx + nb] + 1j * self.Z[:, nx + nb:nx + 2 * nb]

    def state(self, name: str) -> np.ndarray:
        """The time series of a state (e.g. 'G1.omega'); ``results[name]`` takes any column's name."""
        try:
            return self.Z[:, self.system.state_names.index(name)]
        except ValueError:
            raise KeyError(_unknown(name, "state", self.system.state_names)) from None

    def signal(self, name: str) -> np.ndarray:
        """The time series of an algebraic signal (e.g. 'G1.Pe')."""
        try:
            return self.W[:, self.system.signal_names.index(name)]
        except ValueError:
            raise KeyError(_unknown(name, "signal", self.system.signal_names)) from None

    def __getitem__(self, name: str) -> np.ndarray:
        s = self.system
        if name in s.signal_names:
            return self.signal(name)
        if name in s.state_names:
            return self.state(name)
        cols = self.columns()
        if name in cols:
            return cols[name]
        try:        # the names Simulator.get and linearize take (bus<ID>.angle in rad, branch:<name>.p in pu)
            q = s.quantity(name)
        except KeyError:
            raise KeyError(_unknown(name, "column", list(cols))) from None
        if q.kind == "z":
            return self.Z[:, q.index]
        if q.kind == "w":
            return self.W[:, q.index]
        if q.kind == "bus_v":
            return np.abs(self.V[:, q.index])
        if q.kind == "bus_angle":
            return np.angle(self.V[:, q.index]) * q.scale
        sf, _ = s.branches.flows(self.V)
        sf = sf[:, q.index] * self.branch_on[:, q.index]
        return (sf.real if q.kind == "branch_p" else sf.imag) * q.scale

    def columns(self) -> dict[str, np.ndarray]:
        """Every recorded quantity by name: states, signals, bus voltages, branch flows (built once)."""
        if self._cols is not None:
            return self._cols
        s = self.system
        cols: dict[str, np.ndarray] = {}
        for j, name in enumerate(s.state_names):
            cols[name] = self.Z[:, j]
        for j, name in enumerate(s.signal_names):
            if name not in cols:
                cols[name] = self.W[:, j]
        V = self.V
        for k, bus in enumerate(s.bus_ids):
            cols[f"bus{bus}.v"] = np.abs(V[:, k])
            cols[f"bus{bus}.angle_deg"] = np.rad2deg(np.angle(V[:, k]))
        br = s.branches
        sf, _ = br.flows(V)
        sf = sf * self.branch_on
        for k, name in enumerate(br.names):
            cols[f"{name}.p_mw"] = sf[:, k].real * s.base_mva
            cols[f"{name}.q_mvar"] = sf[:, k].imag * s.base_mva
        self._cols = cols
        return cols

    def to_pandas(self):
        """Every column (:meth:`columns`) against the time index ``t``: a new frame at each call, the caller's
        to change."""
        import pandas as pd
        return pd.DataFrame(self.columns(), index=pd.Index(self.t, name="t"), copy=True)

    def save(self, path: str | Path) -> Path:
        """Save as Parquet (.parquet) or CSV (.csv), atomically."""
        path = Path(path)
        if path.suffix == ".parquet":
            # straight through pyarrow from the float buffers: pandas (which pa.array/pa.table import
            # to check their argument) costs a CLI run about a second, more than the simulation
            import pyarrow as pa
            cols = {"t": self.t, **self.columns()}
            arrays = [pa.Array.from_buffers(pa.float64(), len(self), [None, pa.py_buffer(
                np.ascontiguousarray(c, dtype=np.float64))]) for c in cols.values()]
            table = pa.Table.from_arrays(arrays, names=list(cols))
            return atomic_write(path, lambda tmp: write_parquet(table, tmp))
        if path.suffix == ".csv":
            df = self.to_pandas().reset_index()
            return atomic_write(path, lambda tmp: df.to_csv(tmp, index=False))
        raise ValueError(f"cannot save results as '{path.suffix}': use .parquet or .csv")


def _unknown(name: str, kind: str, names: list[str]) -> str:
    import difflib
    close = difflib.get_close_matches(name, names, n=3, cutoff=0.75)
    hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    return f"no {kind} named '{name}' in the results{hint}"
