"""Where commands put what they produce: checked up front, written atomically, never mixed.

Every result folder (``wadc train``, ``wadc reproduce``) is built in a hidden temporary folder next to
its destination and renamed into place only when the command has finished, with a ``manifest.json``
(command, options, versions, the git commit and dirty flag of the source when known, seed, checksums of
the inputs and of every file written, times). A run that
fails or is interrupted removes its temporary folder and leaves the previous result untouched. A single
result file (``simulate --out run.parquet``) is written through a temporary file and gets a sidecar
``run.parquet.manifest.json``. An existing result is replaced only with ``--force``, and a folder only
when wadc wrote it (its ``manifest.json``): a folder of the user's, or the current folder, never. Files and folders
get the modes the user's umask gives (not mkstemp's 0600).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterable

from wadc.errors import OutputError
from wadc.sim.results import atomic_write, umask_mode

MANIFEST = "manifest.json"
#: what file browsers leave in a folder they showed: no reason to keep a wadc result from being replaced
FILE_BROWSER_LITTER = frozenset({".DS_Store", "Thumbs.db", "desktop.ini"})


def finite_or_null(obj):
    """``obj`` as strict JSON has it: a NaN or infinite number becomes None, numpy scalars Python's, through
    dicts, lists and tuples."""
    import numpy as np
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_null(v) for v in obj]
    return obj


def write_json(path: str | Path, obj) -> Path:
    """Strict JSON (any reader parses it), written atomically: a NaN or infinite number becomes null, its
    meaning carried by the fields beside it (e.g. ``settled: false`` next to ``settling_time_s: null``)."""
    text = json.dumps(finite_or_null(obj), indent=1, allow_nan=False)
    return atomic_write(Path(path), lambda tmp: Path(tmp).write_text(text))


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def checksums(paths: Iterable[str | Path]) -> dict[str, str]:
    """sha256 of each file; a folder contributes every file under it (relative names)."""
    out: dict[str, str] = {}
    for p in paths:
        p = Path(p)
        if p.is_dir():
            for f in sorted(q for q in p.rglob("*") if q.is_file()):
                out[str(f)] = sha256_file(f)
        elif p.is_file():
            out[str(p)] = sha256_file(p)
    return out


def versions() -> dict[str, str]:
    from importlib.metadata import version

    import numpy

    import wadc
    # scipy's version from its metadata: importing scipy for it costs more than a short simulation
    return {"wadc": wadc.__version__, "python": platform.python_version(), "numpy": numpy.__version__,
            "scipy": version("scipy")}


def git_source(folder: str | Path | None = None) -> dict | None:
    """The git commit of the code that ran (``folder``: wadc's own source) and whether the tree differed from
    it; None outside a git checkout or without git (a result never fails for want of provenance)."""
    folder = Path(folder) if folder is not None else Path(__file__).resolve().parent.parent
    try:
        run = [subprocess.run(["git", "-C", str(folder), *args], capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip() for args in (["rev-parse", "HEAD"], ["status", "--porcelain"])]
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": run[0], "dirty": bool(run[1])}


def _probe_writable(folder: Path, what: str) -> None:
    """Create (if needed) and write-test ``folder``: a bad path fails before any work, not after it."""
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{what}: '{folder}' is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".wadc-probe-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{what}: cannot write into '{folder}' ({exc.strerror or exc})") from None


def check_file_target(path: str | Path, suffixes: tuple[str, ...], force: bool, what: str = "--out") -> Path:
    """An output file: suffix known, not a folder, its folder writable, not existing unless ``force``."""
    path = Path(path)
    if path.suffix not in suffixes:
        raise OutputError(f"{what} '{path}': unknown suffix '{path.suffix}'; use {' or '.join(suffixes)}")
    if path.is_dir():
        raise OutputError(f"{what} '{path}' is a folder; give a file name ending in {' or '.join(suffixes)}")
    if path.exists() and not force:
        raise OutputError(f"{what} '{path}' exists; pass --force to replace it")
    _probe_writable(path.parent, what)
    return path


def check_dir_target(path: str | Path, force: bool, what: str = "--out") -> Path:
    """An output folder: not a file, its parent writable, not the current folder or one above it, and, if
    it exists and is not empty, a result folder wadc wrote (its ``manifest.json``), replaced only with
    ``force``. A folder of anything else is never replaced: replacing removes what it holds."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{what} '{path}' is a file; give a folder")
    here = Path.cwd().resolve()
    if here == path.resolve() or path.resolve() in here.parents:
        raise OutputError(f"{what} '{path}' is the current folder or holds it; give a folder of its own, "
                          f"e.g. {what} out/run")
    if path.is_dir() and any(path.iterdir()):
        foreign = _not_wadcs(path)
        if foreign:
            raise OutputError(f"{what} '{path}' is not empty and is not a folder wadc wrote ({foreign}); "
                              f"wadc replaces only its own result folders, even with --force: choose another "
                              f"folder")
        if not force:
            raise OutputError(f"{what} '{path}' already holds results; pass --force to replace it "
                              f"(or choose another folder)")
    _probe_writable(path.parent if path.parent != Path("") else Path("."), what)
    return path


def _not_wadcs(folder: Path) -> str:
    """Why ``folder`` is not a result folder wadc wrote ("" when it is): its manifest must be wadc's (a
    command, wadc's version, the files written) and every file in it one the manifest lists, so that
    replacing it removes nothing the user put there."""
    try:
        info = json.loads((folder / MANIFEST).read_text())
    except FileNotFoundError:
        return f"no {MANIFEST}"
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return f"its {MANIFEST} is not one wadc wrote"
    if not (isinstance(info, dict) and isinstance(info.get("command"), str) and isinstance(info.get("files"), dict)
            and isinstance(info.get("versions"), dict) and "wadc" in info["versions"]):
        return f"its {MANIFEST} is not one wadc wrote"
    extra = sorted(str(f.relative_to(folder)) for f in folder.rglob("*")
                   if (f.is_file() or f.is_symlink()) and f != folder / MANIFEST and f.name not in FILE_BROWSER_LITTER
                   and str(f.relative_to(folder)) not in info["files"])
    if extra:
        return (f"it holds {len(extra)} file(s) wadc did not write there: {', '.join(extra[:3])}"
                + (", ..." if len(extra) > 3 else ""))
    return ""


def manifest(command: str, options: dict, seed: int | None, inputs: Iterable[str | Path] = (),
             started: float | None = None) -> dict:
    return {"command": command, "argv": list(sys.argv), "options": {k: _plain(v) for k, v in options.items()},
            "seed": seed, "versions": versions(), "source": git_source(), "inputs": checksums(inputs),
            "started": _iso(started) if started else None, "finished": _iso(time.time()), "complete": True}


def _plain(v):
    return str(v) if isinstance(v, Path) else v


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


class OutputFolder:
    """``with OutputFolder(out, "train", options, seed) as tmp:`` write into ``tmp``; on success it becomes
    ``out`` (with a manifest), on any error or interrupt it is removed and ``out`` keeps its old content."""

    def __init__(self, path: str | Path, command: str, options: dict, seed: int | None = None,
                 inputs: Iterable[str | Path] = (), force: bool = False):
        self.path = Path(path)
        self.command = command
        self.options = options
        self.seed = seed
        self.inputs = list(inputs)
        self.force = force
        self.tmp: Path | None = None

    def __enter__(self) -> Path:
        check_dir_target(self.path, self.force)
        self.started = time.time()
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-", dir=self.path.parent))
        os.chmod(self.tmp, umask_mode(0o777))
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return False
        info = manifest(self.command, self.options, self.seed, self.inputs, self.started)
        written = checksums([self.tmp])
        info["files"] = {str(Path(k).relative_to(self.tmp)): v for k, v in written.items()}
        atomic_write(self.tmp / MANIFEST, lambda t: Path(t).write_text(json.dumps(info, indent=1)))
        old = None
        try:
            if self.path.exists():
                # replaced only after the new result is complete; the old one is removed last
                old = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.old-", dir=self.path.parent))
                os.rmdir(old)
                os.replace(self.path, old)
            os.replace(self.tmp, self.path)
        except OSError as exc:
            if old is not None and old.exists() and not self.path.exists():
                os.replace(old, self.path)
            shutil.rmtree(self.tmp, ignore_errors=True)
            raise OutputError(f"cannot move the result into '{self.path}' ({exc.strerror or exc})") from None
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return False


def write_file_with_manifest(path: str | Path, save, command: str, options: dict, seed: int | None = None,
                             inputs: Iterable[str | Path] = (), stopped: str | None = None,
                             warnings: list[str] = ()) -> Path:
    """Write one result file with ``save(path)`` (atomic itself) and its sidecar manifest. ``stopped``: why
    the run ended early (a diverged run's results so far): the manifest then says ``complete`` false and why;
    ``warnings``: what the run warned of (listed in the manifest)."""
    started = time.time()
    path = Path(path)
    sidecar = Path(f"{path}.{MANIFEST}")
    # the file and its manifest are both complete before either replaces the old pair, so an interrupt
    # leaves the old pair or the new one (or, between the old manifest's removal and the new one's rename,
    # a file without a manifest), never a file beside a manifest that is not its own
    tmp = path.parent / f".{path.stem}.partial-{os.getpid()}{path.suffix}"
    tmp_manifest = path.parent / f".{path.name}.partial-{os.getpid()}.{MANIFEST}"
    try:
        save(tmp)
        info = manifest(command, options, seed, inputs, started)
        if stopped is not None:
            info["complete"], info["stopped"] = False, stopped
        if warnings:
            info["warnings"] = list(warnings)
        info["files"] = {path.name: sha256_file(tmp)}
        tmp_manifest.write_text(json.dumps(info, indent=1))
        os.chmod(tmp_manifest, umask_mode(0o666))
        if sidecar.exists():
            os.unlink(sidecar)
        os.replace(tmp, path)
        os.replace(tmp_manifest, sidecar)
    finally:
        for t in (tmp, tmp_manifest):
            if t.exists():
                t.unlink()
    return path
