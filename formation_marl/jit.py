"""The compiling machinery of the fused kernels (:mod:`formation_marl.fused`): numba, when it
imports, the decorator that caches a kernel under a digest of the formulas' sources, the one
that compiles a formula to be inlined, and the check that the compiled ``atan2`` is numpy's.

numba is optional (the ``fast`` extra): :func:`numba_available` says whether it imports, and
nothing here compiles without it.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import types
from typing import Optional

import numpy as np

import formation_marl.formulas
import formation_marl.geometry
import formation_marl.normals
import formation_marl.observation

try:
    import numba

    NUMBA_IMPORT_ERROR: Optional[ImportError] = None
except ImportError as error:  # numba is an optional extra
    numba = None
    NUMBA_IMPORT_ERROR = error

__all__ = [
    "numba",
    "numba_available",
    "NUMBA_IMPORT_ERROR",
    "KERNEL_SOURCES",
    "SOURCES_DIGEST",
    "kernel",
    "inlined_formula",
    "kernel_angles_are_numpys",
]


def _sources_digest(*modules: types.ModuleType) -> str:
    digest = hashlib.sha256()
    for module in modules:
        digest.update(inspect.getsource(module).encode("utf-8"))
    return digest.hexdigest()[:12]


# numba's on-disk cache of a kernel goes stale only when the file that defines it changes,
# yet the kernels compile in the formulas and freeze the layout's columns. Every cached
# kernel's name carries a digest of those files, so an edited formula or a new field
# compiles afresh instead of loading a kernel that writes the old columns.
KERNEL_SOURCES = (formation_marl.geometry, formation_marl.formulas, formation_marl.observation, formation_marl.normals)
SOURCES_DIGEST = _sources_digest(*KERNEL_SOURCES)
_FORMULA_MODULES = {module.__name__ for module in KERNEL_SOURCES}
_compiled_formulas: dict = {}


def numba_available() -> bool:
    """Whether numba imports (install the ``fast`` extra to get it)."""
    return numba is not None


def kernel(function, parallel: bool = False):
    """``numba.njit(cache=True)``, its cache entry named with :data:`SOURCES_DIGEST`."""
    function.__qualname__ = f"{function.__qualname__}_{SOURCES_DIGEST}"
    return numba.njit(cache=True, parallel=parallel)(function)


def inlined_formula(function):
    """``function`` compiled to be inlined into the kernels, with every formula it calls
    (a function of :data:`KERNEL_SOURCES`) bound to its compiled version, compiled first
    if need be: numba resolves a function's globals when it compiles it and cannot call
    a plain Python function. The same code object, other bindings of those names.

    Inlined into the kernels' numba IR, a formula is cached as part of them; no cache
    of its own, which would not see an edit of a callee in another file."""
    if function in _compiled_formulas:
        return _compiled_formulas[function]
    namespace = function.__globals__
    callees = {
        name: inlined_formula(namespace[name])
        for name in function.__code__.co_names
        if isinstance(namespace.get(name), types.FunctionType) and namespace[name].__module__ in _FORMULA_MODULES
    }
    if callees:
        rebound = types.FunctionType(function.__code__, dict(namespace, **callees), function.__name__, function.__defaults__)
        rebound.__qualname__ = function.__qualname__
        compiled = numba.njit(inline="always")(rebound)
    else:
        compiled = numba.njit(inline="always")(function)
    _compiled_formulas[function] = compiled
    return compiled


def _atan2_loop(y, x, out):
    """``out = arctan2(y, x)`` as the kernels compute it, for :func:`kernel_angles_are_numpys`."""
    for index in range(x.shape[0]):
        out[index] = np.arctan2(y[index], x[index])


@functools.lru_cache(maxsize=1)
def kernel_angles_are_numpys() -> bool:
    """Whether the kernel's own ``atan2`` gives numpy's ``arctan2`` bit for bit, on probes
    from 1e-300 to 1e300 in every quadrant, signed zeros and infinities.

    Then the first pass computes each agent's angle itself, in its threads, beside the
    agent's other geometry; otherwise (a numpy whose ``arctan2`` has a SIMD implementation
    of its own, e.g. SVML with AVX-512) numpy computes them between the passes, so that
    both paths keep the same angles to the last bit either way."""
    if numba is None:
        return False
    rng = np.random.default_rng(0)
    # Ratios near one (where an implementation's polynomial does its work) and far from it.
    near = rng.normal(size=(2, 20_000))
    far = rng.choice([-1.0, 1.0], size=(2, 20_000)) * 10.0 ** rng.uniform(-300, 300, size=(2, 20_000))
    special = np.array([0.0, -0.0, 1.0, -1.0, np.inf, -np.inf, 1e-310, -1e-310])
    y = np.concatenate([near[0], far[0], np.repeat(special, special.size)])
    x = np.concatenate([near[1], far[1], np.tile(special, special.size)])
    compiled = np.empty_like(x)
    kernel(_atan2_loop)(y, x, compiled)
    return bool(np.array_equal(compiled.view(np.uint64), np.arctan2(y, x).view(np.uint64)))
