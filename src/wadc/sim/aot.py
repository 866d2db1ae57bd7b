"""The simulator's kernels compiled ahead of time (numba.pycc), so that a warm run imports no numba.

A whole ``wadc simulate`` on kundur_full spends 0.6-0.8 s importing numba and initialising its compiler
before the first cached kernel loads, against 0.06 s of simulation (docs/benchmarks.md). ``wadc warmup``
therefore also compiles the entry points the simulator calls from Python (``ENTRIES``: the DAE's, on the
complete set of kernels, and the three of the sparse LU's set-up) into one extension module, with the
signatures the warm-up runs called them with. Later processes load that module instead, and numba is
imported only if something else needs it (wadc._jit).

Safety:

- the module is named by the digest of every kernel source (wadc.sim.kernel_cache, the digest that keeps
  numba's cache honest) and its manifest records the digest, Python, numpy and platform it was built for:
  a module of other sources or another interpreter is never loaded (one notice; numba's kernels serve,
  ``wadc warmup`` rebuilds);
- every call checks the argument types (dtype, dimensions, layout, writability, nested tuples) against
  the signatures compiled: a pycc wrapper does not, and would read an array of another layout as if it
  were the compiled one. A call that matches none goes to numba's kernel;
- a failed build (no C compiler, no Python headers, no setuptools) or a module that does not import
  leaves the numba path in place with a one-line notice, never an error.

``WADC_AOT=0`` turns the ahead-of-time kernels off (numba's only); the modules live in wadc's cache folder
(wadc.sim.kernel_cache.user_cache: ``$WADC_CACHE_DIR``, else ``$NUMBA_CACHE_DIR/wadc``, else ~/.cache/wadc),
under ``aot/``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import platform
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

from wadc.sim import kernel_cache

PREFIX = "wadc_aot_"
ENV = "WADC_AOT"
#: entry points called from Python, by module: a run on kundur_full calls these and no other kernel
ENTRIES = {"wadc.sim.dae": ("integrate", "solve_algebraic", "rhs_jacobian_sparse", "dae_rhs", "iteration_values"),
           "wadc.sim.sparse": ("colour_columns", "symbolic_lu", "_destinations")}
FORMAT = 1

_state: dict = {}          # "set": the loaded kernel namespace or None, once looked for
_said: set = set()


def notice(msg: str) -> None:
    """One line on stderr, once per message (the library has no console of its own)."""
    if msg not in _said:
        _said.add(msg)
        print(f"wadc: {msg}", file=sys.stderr)


def enabled() -> bool:
    value = os.environ.get(ENV, "1")
    if value not in ("0", "1"):
        raise ValueError(f"environment variable {ENV}={value!r}: expected 1 (ahead-of-time kernels when built, "
                         f"the default) or 0 (numba's kernels only)")
    return value == "1"


def folder() -> Path:
    return kernel_cache.user_cache() / "aot"


def module_name(digest: str | None = None) -> str:
    return PREFIX + (digest or kernel_cache.source_digest())[:16]


def platform_tag() -> dict:
    """What a built module is only valid for (besides the kernel sources)."""
    return {"python": sys.implementation.cache_tag, "numpy": np.__version__, "machine": platform.machine(),
            "system": platform.system(), "format": FORMAT}


# --- argument types -------------------------------------------------------------------------------------

#: tuples whose keys are kept (the simulator passes the same device-table, network and LU tuples at every call:
#: their keys were 57 of the 147 us of a 20 ms ``advance`` on kundur-textbook, docs/benchmarks.md). A tuple is
#: immutable, but its arrays are not: assigning an array's ``shape``, ``dtype`` or ``flags.writeable`` in place
#: would leave the kept key stale and send it to a compiled variant of other types. Only tuples whose arrays are
#: never changed that way may be passed (the simulator's own: nothing in wadc assigns them). The tuple is held
#: (its id cannot be reused meanwhile); 24 keys are eight simulators' three tuples (tables, network, LU), so
#: interleaved runs keep theirs, and the few kept bound the memory held after a simulator is gone
TUPLE_KEYS_KEPT = 24
_TUPLE_KEYS: dict[int, tuple] = {}


#: numpy's flag bits (NPY_ARRAY_C_CONTIGUOUS, _F_CONTIGUOUS, _ALIGNED, _WRITEABLE) that, with the dtype and
#: the number of dimensions, decide an array's key: together they determine :func:`_value_key` of it exactly
_ARRAY_FLAG_BITS = 0x1 | 0x2 | 0x100 | 0x400
#: array keys by (dtype, ndim, those flag bits): a few entries (one per kind of array passed), never stale
_ARRAY_KEYS: dict[tuple, tuple] = {}
_SCALAR_KEYS = {bool: "bool", np.bool_: "bool", int: "int64", np.int64: "int64", float: "float64",
                np.float64: "float64"}


def value_key(x):
    """The compiled type an argument would be given (numba.typeof's distinctions that change the code).

    Called for every argument of every kernel call (22 per integrator call), so the common kinds take a
    short way: an array's key is looked up by its dtype, ndim and flag bits (one attribute each; the full
    derivation cost 0.8 us an argument, 18 of a stepped call's 51 us on Kundur), a scalar's by its exact
    type, a tuple's by the tuple itself. Anything else (subclasses included) is derived in full."""
    t = type(x)
    if t is np.ndarray:
        probe = (x.dtype, x.ndim, x.flags.num & _ARRAY_FLAG_BITS)
        key = _ARRAY_KEYS.get(probe)
        if key is None:
            key = _ARRAY_KEYS[probe] = _value_key(x)
        return key
    key = _SCALAR_KEYS.get(t)
    if key is not None:
        return key
    if t is tuple:
        hit = _TUPLE_KEYS.get(id(x))
        if hit is not None and hit[0] is x:
            return hit[1]
        key = _value_key(x)
        if len(_TUPLE_KEYS) >= TUPLE_KEYS_KEPT:
            _TUPLE_KEYS.clear()          # one step, safe from another thread's calls (no iteration)
        _TUPLE_KEYS[id(x)] = (x, key)    # an argument's own tuple, not the tuples inside it
        return key
    return _value_key(x)


def _value_key(x):
    if isinstance(x, np.ndarray):
        f = x.flags
        layout = "C" if f.c_contiguous else "F" if f.f_contiguous else "A"
        return ("array", x.dtype.str, x.ndim, layout, bool(f.writeable), bool(f.aligned))
    if isinstance(x, tuple):
        return ("tuple",) + tuple(_value_key(v) for v in x)
    if isinstance(x, (bool, np.bool_)):
        return "bool"
    if isinstance(x, (int, np.int64)):
        return "int64"
    if isinstance(x, (float, np.float64)):
        return "float64"
    return ("other", type(x).__name__)


def type_key(t):
    """:func:`value_key` of a numba type (at build time, numba loaded)."""
    from numba.core import types as nt
    from numba.np.numpy_support import as_dtype
    if isinstance(t, nt.Array):
        return ("array", as_dtype(t.dtype).str, t.ndim, t.layout, bool(t.mutable), bool(t.aligned))
    if isinstance(t, nt.BaseTuple):
        return ("tuple",) + tuple(type_key(v) for v in t.types)
    if isinstance(t, nt.Boolean):
        return "bool"
    if t == nt.int64:
        return "int64"
    if t == nt.float64:
        return "float64"
    raise TypeError(f"no ahead-of-time export for argument type {t}")


def _tuples(obj):
    """JSON lists back to the tuples of :func:`value_key`."""
    return tuple(_tuples(v) for v in obj) if isinstance(obj, list) else obj


class Entry:
    """One entry point: its compiled variants by argument types, numba's kernel for anything else."""

    ahead_of_time = True

    def __init__(self, name: str, variants: dict, fallback):
        self.__name__ = name
        self.variants = variants
        self.fallback = fallback

    def __call__(self, *args):
        fn = self.variants.get(tuple(map(value_key, args)))
        if fn is None:
            notice(f"{self.__name__}: no ahead-of-time variant for these argument types, numba's kernel serves")
            return self.fallback(*args)
        return fn(*args)

    def __repr__(self):
        return f"<ahead-of-time kernel {self.__name__} ({len(self.variants)} variants)>"


# --- loading --------------------------------------------------------------------------------------------

def kernel_set():
    """The kernel namespace on the ahead-of-time module for the current sources (a module with the
    attributes of wadc.sim.dae), or None: not built, stale, turned off, or failed to load (said once)."""
    if "set" not in _state:
        _state["set"] = _load() if enabled() else None
    return _state["set"]


def _load():
    where = folder()
    name = module_name()
    manifest = where / f"{name}.json"
    if not manifest.exists():
        if any(where.glob(f"{PREFIX}*.json")):
            notice("ahead-of-time kernels were built for other kernel sources and are not used (numba's "
                   "kernels serve); 'wadc warmup' rebuilds them")
        return None
    try:
        meta = json.loads(manifest.read_text())
        if meta.get("digest") != kernel_cache.source_digest() or meta.get("platform") != platform_tag():
            notice(f"ahead-of-time kernels in {where} were built for other sources or another Python/numpy and "
                   f"are not used (numba's kernels serve); 'wadc warmup' rebuilds them")
            return None
        path = where / meta["file"]
        spec = importlib.util.spec_from_file_location(name, path)
        if spec is None:
            raise ImportError(f"no extension module at {path}")
        ext = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(ext)
        return _namespace(ext, meta["exports"])
    except Exception as exc:         # a broken or partial build must never stop a run: numba's kernels serve
        notice(f"ahead-of-time kernels in {where} could not be loaded ({type(exc).__name__}: {exc}); numba's "
               f"kernels serve; 'wadc warmup' rebuilds them")
        return None


def _namespace(ext, exports: dict):
    """wadc.sim.dae's attributes with the entry points replaced by :class:`Entry` objects on ``ext``; the
    sparse LU's set-up functions replaced likewise in wadc.sim.sparse (called from Python only)."""
    from wadc.sim import dae
    variants: dict = {}
    for item in exports:
        variants.setdefault((item["module"], item["entry"]), {})[_tuples(item["args"])] = getattr(ext, item["symbol"])
    ns = types.ModuleType(ext.__name__, "wadc.sim.dae's kernels compiled ahead of time")
    ns.__dict__.update({k: v for k, v in vars(dae).items() if not k.startswith("__")})
    ns.__name__ = ext.__name__
    for modname, names in ENTRIES.items():
        mod = sys.modules[modname]
        for n in names:
            if (modname, n) not in variants:
                continue                               # never called in the warm-up: numba's kernel serves
            current = getattr(mod, n)
            fallback = current.fallback if isinstance(current, Entry) else current
            entry = Entry(n, variants[(modname, n)], fallback)
            if modname == "wadc.sim.dae":
                setattr(ns, n, entry)
            else:
                setattr(mod, n, entry)
    # the Python-level wrapper that calls two entry points: the same code, bound to this namespace
    ns.analyse = types.FunctionType(dae.analyse.__code__, ns.__dict__, "analyse", dae.analyse.__defaults__)
    return ns


# --- building -------------------------------------------------------------------------------------------

def build(log=None) -> Path | None:
    """Compile the entry points, for every signature numba compiled them with in this process, into the
    module for the current sources; older modules are removed. Returns its path, or None if it could not be
    built (said in one line: the numba path stays)."""
    say = log or notice
    from wadc import _jit
    _jit.load_numba()
    where = folder()
    digest = kernel_cache.source_digest()
    name = module_name(digest)
    t0 = time.perf_counter()
    try:
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")          # numba.pycc is deprecated (still in numba 0.68)
            from numba.pycc import CC
        exports, cc = [], CC(name)
        for modname, names in ENTRIES.items():
            mod = sys.modules[modname]
            for n in names:
                disp = getattr(mod, n)
                disp = disp.fallback if isinstance(disp, Entry) else disp
                for i, cres in enumerate(list(disp.overloads.values())):
                    sig = cres.signature
                    symbol = f"{modname.rsplit('.', 1)[1]}__{n}__{i}"
                    cc.export(symbol, sig)(disp.py_func)
                    exports.append({"module": modname, "entry": n, "symbol": symbol,
                                    "args": [type_key(a) for a in sig.args]})
        if not exports:
            say("ahead-of-time kernels not built: no entry point was compiled in this process")
            return None
        where.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=where, prefix=".build-") as tmp:
            cc.output_dir = tmp
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cc.compile()
            built = next(Path(tmp).glob(f"{name}*"))
            target = where / built.name
            os.replace(built, target)
        meta = {"digest": digest, "platform": platform_tag(), "file": target.name, "exports": exports,
                "built": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        tmpm = where / f".{name}.{os.getpid()}.json"
        tmpm.write_text(json.dumps(meta))
        os.replace(tmpm, where / f"{name}.json")     # the manifest last: a half-written module is never used
    except Exception as exc:        # no compiler, headers or setuptools: the numba path stays, said once
        why = (str(exc).strip().splitlines() or [""])[0][:200]
        say(f"ahead-of-time kernels not built ({type(exc).__name__}: {why}); numba's kernels serve")
        return None
    for f in where.glob(f"{PREFIX}*"):
        if not f.name.startswith(name):
            f.unlink(missing_ok=True)
    _state.pop("set", None)
    say(f"ahead-of-time kernels: {len(exports)} entry points compiled in {time.perf_counter() - t0:.1f} s into "
        f"{target}")
    return target
