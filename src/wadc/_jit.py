"""``njit`` without importing numba until a kernel is compiled or called through numba.

Importing numba and initialising its compiler costs 0.6-0.8 s of every process (docs/benchmarks.md), more
than a whole simulation of kundur_full. A run on ahead-of-time compiled kernels (wadc.sim.aot) needs none
of it, so every wadc module decorates its kernels with this ``njit``: it records the function and its
options and returns a placeholder. The first use of any placeholder (a call, or an attribute such as
``_cache`` or ``py_func``) imports numba and turns *every* recorded function into the dispatcher
``numba.njit(**options)`` would have made at import (same function, same options, same on-disk cache),
and puts the dispatchers in place of the placeholders in every loaded module, so that compiled callers
resolve their callees' globals to dispatchers as before (a placeholder kept elsewhere, e.g. as a class
attribute, still works from Python: it calls its dispatcher). Modules imported after that get
dispatchers directly.

Hooks registered with :func:`on_numba` run once, right after, before any kernel is compiled or loaded
from numba's cache (wadc.sim.kernel_cache drops stale caches there).

Quick first compile (:func:`allow_quick`, :func:`use_quick`): a one-off run whose kernels are cached
nowhere compiles them with LLVM's optimisation off (``NUMBA_OPT=0``) into a numba cache folder of their own,
never mixed with the full-speed one (numba's cache index does not record the optimisation level, and a
cached callee is linked into its callers as it was compiled). On kundur_full that saves about a sixth of
the first run's CPU time (16.4 against 19.7 s, medians of three pairs under load; LLVM is about 40 % of
numba's compile) for a simulation about ten times slower (0.12 s instead of 0.013 s for the 10 s study;
the same numbers bit for bit: LLVM reorders no floating-point operation at any level without fast-math; the
dense LU kernels are fast-math, so this holds for the sparse path, the one `wadc simulate` uses).
``wadc warmup`` builds the full-speed kernels, which every later run prefers. Only cases of up to
``cli.QUICK_MAX_BUSES`` buses take this path (the slower simulation grows with the case, the compile does not),
and a numba whose internals moved gets the ordinary compile (:func:`use_quick` restores what it changed).
"""

from __future__ import annotations

import sys
import threading

_pending: list["_Lazy"] = []
_hooks: list = []
_lock = threading.RLock()
_numba = None
_made: list = []           # every dispatcher made through this njit (a switch of cache folder re-targets them)
_quick: dict = {"folder": None, "active": False}


class _Lazy:
    """A kernel not yet handed to numba."""

    ahead_of_time = False       # asked by wadc.sim.kernel_cache without loading numba

    def __init__(self, func, options: dict):
        self.py_func = func
        self.options = options
        self.real = None
        self.__wrapped__ = func
        self.__name__ = func.__name__
        self.__qualname__ = func.__qualname__
        self.__module__ = func.__module__
        self.__doc__ = func.__doc__

    def __call__(self, *args, **kwargs):
        return _dispatcher(self)(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(_dispatcher(self), name)

    def __repr__(self):
        return f"<kernel {self.__module__}.{self.__qualname__} (numba not loaded yet)>"


def njit(*args, **options):
    """As ``numba.njit`` (used bare or with options), numba imported on first use."""
    def decorate(func):
        with _lock:
            if _numba is not None:
                disp = _numba.njit(**options)(func)
                _made.append(disp)
                return disp
            lazy = _Lazy(func, options)
            _pending.append(lazy)
            return lazy
    if args and callable(args[0]) and not options and len(args) == 1:
        return decorate(args[0])
    if args:
        raise TypeError("wadc._jit.njit takes the kernel function or keyword options only")
    return decorate


def on_numba(hook) -> None:
    """Run ``hook()`` once numba is loaded, before any kernel is compiled or loaded (now, if it is)."""
    with _lock:
        if _numba is None:
            _hooks.append(hook)
            return
    hook()


def load_numba():
    """Import numba and make every recorded kernel a numba dispatcher (idempotent). Returns numba."""
    global _numba
    with _lock:
        if _numba is not None:
            return _numba
        import numba
        for lazy in _pending:
            lazy.real = numba.njit(**lazy.options)(lazy.py_func)
            _made.append(lazy.real)
        swap = {id(lz): lz.real for lz in _pending}
        # callers compiled later resolve their globals at typing time: they must find dispatchers there
        for mod in list(sys.modules.values()):
            d = getattr(mod, "__dict__", None)
            if not isinstance(d, dict):
                continue
            for k, v in list(d.items()):
                if type(v) is _Lazy and id(v) in swap:
                    d[k] = swap[id(v)]
        _pending.clear()
        _numba = numba
        hooks = list(_hooks)
        _hooks.clear()
    for hook in hooks:
        hook()
    return _numba


def allow_quick(folder) -> None:
    """Let this process compile kernels cached nowhere at the lowest optimisation, cached in ``folder``
    (a one-off command: ``wadc simulate``); :func:`use_quick` is then called by whoever finds them uncached.
    ``None`` withdraws the permission (a quick cache already in use stays in use)."""
    _quick["folder"] = None if folder is None else str(folder)


def quick_allowed() -> bool:
    return _quick["folder"] is not None


def quick_active() -> bool:
    return _quick["active"]


def use_quick() -> str | None:
    """From now on compile at LLVM's lowest optimisation and cache in the quick folder (every dispatcher made
    so far and every one made later). Only before any kernel is compiled or loaded in this process (numba's
    target machine is then made again at level 0: the level the machine code is generated at, most of the
    saving); otherwise nothing changes and None is returned. Idempotent; returns the folder."""
    if _quick["folder"] is None:
        raise RuntimeError("wadc._jit.use_quick: the quick first compile was not allowed in this process")
    load_numba()
    with _lock:
        if _quick["active"]:
            return _quick["folder"]
        from numba.core import caching, codegen, config, registry
        from numba.core.dispatcher import Dispatcher
        from numba.core.runtime import nrt
        seen = {id(d) for d in _made}
        # dispatchers made by numba.njit directly (not through this module) must not cache level-0 code in the
        # full-speed folder either
        found = [v for mod in list(sys.modules.values()) for v in list(getattr(mod, "__dict__", {}).values())
                 if isinstance(v, Dispatcher) and id(v) not in seen]
        if any(d.overloads for d in _made + found) or nrt.rtsys._init:
            return None             # code of the current target machine exists: it must not be mixed
        context = registry.cpu_target.target_context
        saved = (config.OPT, config.CACHE_DIR, context._internal_codegen)
        try:
            config.OPT = config._process_opt_level("0")
            config.CACHE_DIR = _quick["folder"]
            _drop_dead_globals()
            context._internal_codegen = codegen.JITCPUCodegen("numba.exec")
            for d in _made + found:
                if not isinstance(d._cache, caching.NullCache):
                    d.enable_caching()      # a new locator: config.CACHE_DIR is read when it is made
        except Exception:
            # these are numba internals: a numba that moved them gets the ordinary full-speed compile
            config.OPT, config.CACHE_DIR, context._internal_codegen = saved
            _restore_pass_manager()
            try:
                for d in _made + found:
                    if not isinstance(d._cache, caching.NullCache):
                        d.enable_caching()      # back to the full-speed folder
            except Exception:
                for d in _made + found:
                    d._cache = caching.NullCache()    # no cache at all rather than level 0 in the wrong one
            return None
        _quick["active"] = True
    return _quick["folder"]


def _drop_dead_globals() -> None:
    """At level 0 a kernel keeps the address of every ``inline="always"`` helper it inlined, as an unused
    global (numba's "dynamic globals", LLVM's global DCE removes them at level 1 and up), and numba will not
    cache a kernel with such an address: every run would compile again. So the unoptimised module passes
    end with the two cheap passes that remove them (dead instructions, then dead globals)."""
    from numba.core import codegen, config
    cls = codegen.JITCPUCodegen
    if getattr(cls._module_pass_manager, "_wadc_quick", False):
        return
    plain = cls._module_pass_manager

    def module_pass_manager(self, **kwargs):
        pm, pb = plain(self, **kwargs)
        if int(config.OPT) == 0:
            pm.add_dead_code_elimination_pass()
            pm.add_global_dead_code_eliminate_pass()
        return pm, pb
    module_pass_manager._wadc_quick = True
    module_pass_manager._wadc_plain = plain
    cls._module_pass_manager = module_pass_manager


def _restore_pass_manager() -> None:
    try:
        from numba.core import codegen
        patched = codegen.JITCPUCodegen._module_pass_manager
        if getattr(patched, "_wadc_quick", False):
            codegen.JITCPUCodegen._module_pass_manager = patched._wadc_plain
    except Exception:
        pass


def _dispatcher(lazy: _Lazy):
    if lazy.real is None:
        load_numba()
    return lazy.real
