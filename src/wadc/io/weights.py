"""Controller weights that carry their identity: a validated ``.npz`` container for any controller.

A file holds named float arrays plus one JSON header (stored as a uint8 array, so ``np.load`` runs with
``allow_pickle=False`` and nothing in the file is ever executed):

    format     "wadc-weights", version FORMAT_VERSION
    kind       the controller family, e.g. "acd" (adaptive critic), "lqr", "sb3-ppo"
    label      what the weights are for, e.g. "wac" or "wac-no-wind" (the CLI's --controller key)
    channels   the wide-area inputs the controller drives, in order (a channel it never moves is absent)
    fingerprint  sha256 of the system the weights were trained on (:func:`case_fingerprint`), or null
    config     the controller's configuration (plain JSON)
    meta       free provenance (seed, budget, training run id)
    arrays     name -> shape of every array
    checksum   sha256 over the header (without this field) and every array's bytes

:func:`load_weights` refuses, with a :class:`~wadc.errors.WeightsError` naming the file and the reason,
anything that is not exactly such a file (missing, empty, truncated, not a zip, object or non-float
arrays, non-finite values, shapes that disagree with the header, checksum mismatch, another format
version) and, through :func:`check_identity`, weights that belong to another controller, channel set or
system.
"""

from __future__ import annotations

import hashlib
import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wadc.errors import WeightsError

FORMAT = "wadc-weights"
FORMAT_VERSION = 1
_HEADER = "__header__"


@dataclass
class Weights:
    kind: str
    arrays: dict[str, np.ndarray]
    config: dict = field(default_factory=dict)
    channels: list[str] = field(default_factory=list)
    label: str | None = None
    fingerprint: str | None = None
    meta: dict = field(default_factory=dict)


def case_fingerprint(case) -> str:
    """sha256 of a case's system data (buses, branches, loads, devices), not its scenarios or variants:
    two cases that simulate the same plant share a fingerprint. Fields at their defaults are left out, so a
    new optional field of the case schema does not orphan weights trained before it existed."""
    data = case.model_dump(mode="json", by_alias=True, exclude={"scenarios", "variants"}, exclude_defaults=True)
    data.get("system", {}).pop("description", None)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def checksum_of(header: dict, arrays: dict[str, np.ndarray]) -> str:
    """sha256 over a JSON header (its own "checksum" field left out) and the named arrays' shapes and bytes."""
    h = hashlib.sha256(json.dumps({k: v for k, v in header.items() if k != "checksum"}, sort_keys=True).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name], dtype=np.float64)
        h.update(name.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_weights(path: str | Path, w: Weights) -> Path:
    """Write ``w`` atomically (mode per the user's umask)."""
    from wadc.sim.results import atomic_write
    arrays = {}
    for name, a in w.arrays.items():
        a = np.asarray(a)
        if name == _HEADER or a.dtype.kind != "f" or not np.all(np.isfinite(a)):
            raise WeightsError(f"{path}: array '{name}' must be finite floats to be saved")
        arrays[name] = a.astype(np.float64)
    header = {"format": FORMAT, "version": FORMAT_VERSION, "kind": w.kind, "label": w.label,
              "channels": list(w.channels), "fingerprint": w.fingerprint, "config": w.config, "meta": w.meta,
              "arrays": {k: list(a.shape) for k, a in arrays.items()}}
    try:
        header["checksum"] = checksum_of(header, arrays)
        blob = json.dumps(header, allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise WeightsError(f"{path}: configuration is not plain finite JSON ({exc})") from None

    def write(tmp):
        with open(tmp, "wb") as fh:
            np.savez(fh, **{_HEADER: np.frombuffer(blob, dtype=np.uint8)}, **arrays)
    return atomic_write(Path(path), write)


def open_npz(path: Path):
    """``np.load`` of a file that must be an .npz archive of plain arrays, never unpickled. A file that is not a
    zip archive is refused by its first bytes, before numpy reads it (numpy would guess 'pickled data' for any
    unknown file and suggest loading it unsafely)."""
    with open(path, "rb") as fh:
        head = fh.read(4)
    if head not in (b"PK\x03\x04", b"PK\x05\x06"):       # a zip's first member, or an empty zip
        what = "a single .npy array" if head == b"\x93NUM" else f"it starts with {head!r}"
        raise WeightsError(f"{path}: not an .npz archive ({what})")
    try:
        return _PlainArrays(np.load(path, allow_pickle=False), path)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise WeightsError(f"{path}: not a readable .npz of plain arrays ({exc})") from None


class _PlainArrays:
    """An open .npz whose members must be .npy arrays: numpy hands back the raw bytes of any other member."""

    def __init__(self, npz, path: Path):
        self._npz, self._path = npz, path
        self.files = npz.files

    def __getitem__(self, name: str) -> np.ndarray:
        value = self._npz[name]
        if not isinstance(value, np.ndarray):
            raise WeightsError(f"{self._path}: member '{name}' is not a .npy array (not a wadc weights file)")
        return value

    def __contains__(self, name: str) -> bool:
        return name in self.files

    def close(self) -> None:
        self._npz.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def load_weights(path: str | Path, kind: str | None = None) -> Weights:
    """Read and verify a weights file; ``kind`` (if given) must match."""
    path = Path(path)
    if not path.exists():
        raise WeightsError(f"{path}: no such weights file")
    if path.is_dir():
        raise WeightsError(f"{path}: is a folder, not a weights file (.npz)")
    if path.stat().st_size == 0:
        raise WeightsError(f"{path}: empty file, not a weights file")
    data = open_npz(path)
    raw: dict[str, np.ndarray] = {}
    with data:
        for name in data.files:
            try:
                raw[name] = data[name]
            except WeightsError:
                raise
            except ValueError as exc:          # object arrays need pickle, which is never allowed
                raise WeightsError(f"{path}: array '{name}' cannot be read without executing code "
                                   f"(object array?): {exc}") from None
            except (OSError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile, KeyError) as exc:
                raise WeightsError(f"{path}: truncated or corrupted (array '{name}': {exc})") from None
            except Exception as exc:           # zlib.error and friends from a damaged member
                raise WeightsError(f"{path}: truncated or corrupted (array '{name}': {exc})") from None
    if _HEADER not in raw:
        if "config_json" in raw:
            raise WeightsError(f"{path}: saved by an older wadc without identity (controller kind, channels, "
                               f"system, checksum); retrain with: wadc train")
        raise WeightsError(f"{path}: no wadc header (not a wadc weights file)")
    hdr = raw.pop(_HEADER)
    if hdr.dtype != np.uint8 or hdr.ndim != 1:
        raise WeightsError(f"{path}: malformed header (dtype {hdr.dtype}, shape {hdr.shape})")
    try:
        header = json.loads(hdr.tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsError(f"{path}: header is not valid JSON ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise WeightsError(f"{path}: header does not describe a {FORMAT} file")
    if header.get("version") != FORMAT_VERSION:
        raise WeightsError(f"{path}: format version {header.get('version')!r}, this wadc reads version "
                           f"{FORMAT_VERSION}")
    for key, typ in (("kind", str), ("channels", list), ("config", dict), ("meta", dict), ("arrays", dict),
                     ("checksum", str)):
        if not isinstance(header.get(key), typ):
            raise WeightsError(f"{path}: header field '{key}' missing or not a {typ.__name__}")
    if not all(isinstance(c, str) for c in header["channels"]):
        raise WeightsError(f"{path}: header field 'channels' must list channel names")
    declared = header["arrays"]
    if set(declared) != set(raw):
        missing, extra = sorted(set(declared) - set(raw)), sorted(set(raw) - set(declared))
        raise WeightsError(f"{path}: arrays disagree with the header (missing {missing}, unexpected {extra})")
    for name, a in raw.items():
        if a.dtype.kind != "f":
            raise WeightsError(f"{path}: array '{name}' has dtype {a.dtype}, expected floats")
        if list(a.shape) != list(declared[name]):
            raise WeightsError(f"{path}: array '{name}' has shape {a.shape}, header says {tuple(declared[name])}")
        if not np.all(np.isfinite(a)):
            raise WeightsError(f"{path}: array '{name}' holds non-finite values")
    if checksum_of(header, raw) != header["checksum"]:
        raise WeightsError(f"{path}: checksum mismatch (the file was damaged or edited after it was saved)")
    if kind is not None and header["kind"] != kind:
        raise WeightsError(f"{path}: weights of a '{header['kind']}' controller, not '{kind}'")
    return Weights(header["kind"], {k: v.astype(np.float64) for k, v in raw.items()}, header["config"],
                   header["channels"], header.get("label"), header.get("fingerprint"), header["meta"])


def check_identity(w: Weights, path: str | Path, *, label: str | None = None, channels: list[str] | None = None,
                   fingerprint: str | None = None, what: str = "this run") -> None:
    """Refuse weights made for another controller (label, channels) or another system (fingerprint)."""
    if label is not None and w.label is not None and w.label != label:
        raise WeightsError(f"{path}: these are '{w.label}' weights, but {what} needs '{label}' weights")
    if channels is not None and list(channels) != list(w.channels):
        raise WeightsError(f"{path}: the weights drive {w.channels or 'no channels'}, but {what} drives "
                           f"{list(channels)}")
    if fingerprint is not None and w.fingerprint != fingerprint:
        raise WeightsError(f"{path}: trained on another system (fingerprint {str(w.fingerprint)[:12]}, "
                           f"{what} simulates {fingerprint[:12]})")


def check_config_types(config: dict, defaults: dict) -> list[str]:
    """Problems of a JSON config against a dataclass's defaults: unknown keys, wrong types, non-finite."""
    problems = []
    for k, v in config.items():
        if k not in defaults:
            problems.append(f"unknown field '{k}'")
            continue
        d = defaults[k]
        if isinstance(d, bool):
            ok = isinstance(v, bool)
        elif isinstance(d, int):
            ok = isinstance(v, int) and not isinstance(v, bool)
        elif isinstance(d, float):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        elif isinstance(d, (tuple, list)):
            ok = (isinstance(v, list) and len(v) == len(d)
                  and all(isinstance(e, type(f)) and not isinstance(e, bool) for e, f in zip(v, d)))
            if ok and all(isinstance(e, int) for e in v):
                ok = all(e > 0 for e in v)
        else:
            ok = isinstance(v, type(d))
        if not ok:
            problems.append(f"field '{k}' = {v!r} is not a valid {type(d).__name__}")
    return problems
