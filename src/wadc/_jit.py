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
"""

from __future__ import annotations

import sys
import threading

_pending: list["_Lazy"] = []
_hooks: list = []
_lock = threading.RLock()
_numba = None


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
                return _numba.njit(**options)(func)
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


def _dispatcher(lazy: _Lazy):
    if lazy.real is None:
        load_numba()
    return lazy.real
