"""Numba's on-disk kernel cache, kept honest across the modules the simulator's kernels come from.

Numba keys a cached function on its own source file and bytecode only. The DAE kernels (sim/dae.py)
link the model kernels (models/*.py) and the sparse LU (sim/sparse.py), and the model kernels inline
helpers of models/base.py and machines.py: an edit of any of those files leaves caches that numba
still considers fresh. So one digest of all kernel sources is kept next to the DAE kernels' cache;
when it differs, every cached kernel of those modules is dropped before anything is loaded, and they
are compiled again on first use (``wadc warmup`` does that ahead and reports it).

The cache lives where numba puts it: beside the sources (``__pycache__``), under ``NUMBA_CACHE_DIR``
when set, or in the user's cache folder when the package folder is read-only.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path
from types import ModuleType

STAMP = "wadc-kernels.sha1"
_ROOT = Path(__file__).resolve().parent.parent          # the wadc package


def user_cache() -> Path:
    """wadc's own cache folder (ahead-of-time kernels, pivot sequences): ``$WADC_CACHE_DIR``, else
    ``$NUMBA_CACHE_DIR/wadc`` when that is set (an isolated numba cache isolates this one too), else the
    user's cache folder (``$XDG_CACHE_HOME`` or ``~/.cache``)/wadc."""
    if os.environ.get("WADC_CACHE_DIR"):
        return Path(os.environ["WADC_CACHE_DIR"])
    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"]) / "wadc"
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "wadc"


def kernel_sources() -> list[Path]:
    """Every source file whose edit can change a compiled simulator kernel: the model package (kernels and
    the helpers they inline), the DAE kernels and the sparse LU. A fixed list of files, not the modules
    imported so far, so that every process computes the same digest whatever it imported first."""
    return sorted((_ROOT / "models").glob("*.py")) + [_ROOT / "sim" / "dae.py", _ROOT / "sim" / "sparse.py"]


def _cached_dispatchers(module: ModuleType) -> list:
    return [v for v in vars(module).values()
            if getattr(v, "__module__", None) == module.__name__ and hasattr(getattr(v, "_cache", None), "_cache_path")]


def kernel_modules() -> list[ModuleType]:
    """The imported modules defined by :func:`kernel_sources` that hold cached numba kernels."""
    files = {p.resolve() for p in kernel_sources()}
    mods = [m for _, m in sorted(sys.modules.items())
            if m is not None and getattr(m, "__file__", None) and Path(m.__file__).resolve() in files]
    return [m for m in mods if _cached_dispatchers(m)]


def source_digest() -> str:
    h = hashlib.sha1()
    for p in kernel_sources():
        h.update(p.relative_to(_ROOT).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def drop_stale(anchor) -> tuple[Path, bool]:
    """Check the kernel cache against the current sources, before any kernel is loaded.

    ``anchor`` is a cached dispatcher whose cache folder keeps the stamp (the DAE integrator). Returns the
    folder and whether a stale cache was dropped."""
    where = Path(anchor._cache._cache_path)
    try:
        digest = source_digest()
        stamp = where / STAMP
        if stamp.exists() and stamp.read_text() == digest:
            return where, False
        # numba keeps each source folder's kernels in a folder of its own (models, sim)
        folders = {Path(_cached_dispatchers(m)[0]._cache._cache_path) for m in kernel_modules()}
        stems = {p.stem for p in kernel_sources()}
        stale = [f for folder in folders for stem in stems for f in folder.glob(f"{stem}.*.nb[ic]")]
        for f in stale:
            f.unlink(missing_ok=True)
        where.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest)
        return where, bool(stale)
    except OSError:              # a read-only cache: numba then compiles in memory, nothing to drop
        return where, False


def is_cached(*dispatchers) -> bool | None:
    """True if every dispatcher has a cache entry for its current source (numba will load rather than
    compile it) or is compiled ahead of time (wadc.sim.aot); None when numba's cache index cannot be read (then nothing is claimed)."""
    try:
        return all(getattr(d, "ahead_of_time", False) or bool(d._cache._cache_file._load_index()) for d in dispatchers)
    except Exception:            # numba's private index format changed: say nothing rather than guess
        return None
