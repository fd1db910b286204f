"""One source for the compiled and the plain path: :func:`compiled`.

The filter's equations are written once, as plain scalar/array Python that numba can compile
(:mod:`.rotations`, :mod:`.model`, :mod:`.predict_kernel`, :mod:`.update_kernel`). With numba
installed, :func:`compiled` hands numba the very function objects the plain path would run;
without it (or with ``NUMBA_DISABLE_JIT=1``: :data:`AVAILABLE` is False) the same functions
run uncompiled, so the two paths
cannot disagree.
"""
from __future__ import annotations

import types

__all__ = ["AVAILABLE", "compiled"]

try:                                                   # numba is optional for correctness
    from numba import config as _numba_config
    from numba import njit
    AVAILABLE = not _numba_config.DISABLE_JIT          # NUMBA_DISABLE_JIT=1: the plain path
except ImportError:                                    # pragma: no cover - exercised without numba
    njit = None
    AVAILABLE = False

_PACKAGE = __name__.split(".")[0]
_DONE: dict = {}


def compiled(fn, **callees):
    """``fn`` compiled by numba (machine code cached on disk), or ``fn`` itself without numba.

    numba cannot call plain Python functions, so every global name of ``fn`` that refers to a
    function of this package is rebound to that function's compiled version (recursively);
    ``callees`` rebinds further names explicitly. Each function is compiled once per process.
    """
    if not AVAILABLE:
        return fn
    key = (fn, tuple(sorted(callees.items())))
    if key in _DONE:
        return _DONE[key]
    g = dict(fn.__globals__)
    for name in fn.__code__.co_names:
        v = g.get(name)
        if (isinstance(v, types.FunctionType) and v is not fn
                and (v.__module__ or "").split(".")[0] == _PACKAGE):
            g[name] = compiled(v)
    g.update(callees)
    f = types.FunctionType(fn.__code__, g, fn.__name__, fn.__defaults__, fn.__closure__)
    f.__qualname__ = "compiled_" + fn.__name__
    f.__module__ = fn.__module__
    out = njit(cache=True, nogil=True)(f)
    _DONE[key] = out
    return out
