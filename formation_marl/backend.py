"""Which backend runs the per-step formulas: the compiled kernels of
:mod:`formation_marl.fused` (numba, the ``fast`` extra) or the numpy fallback.

``backend="auto"`` (the default of :class:`~formation_marl.config.EnvConfig`) takes numba
when it imports, unless the environment variable ``FORMATION_MARL_BACKEND=numpy`` forces
the fallback; ``"numba"`` without numba is an ``ImportError``.
"""

from __future__ import annotations

import os

from formation_marl.jit import numba_available

__all__ = ["BACKEND_VARIABLE", "resolve_backend", "numba_enabled"]

# Environment variable that overrides backend="auto": "numpy" forces the fallback.
BACKEND_VARIABLE = "FORMATION_MARL_BACKEND"


def resolve_backend(requested: str) -> str:
    """The backend that runs for ``requested`` (``"auto"``, ``"numba"`` or ``"numpy"``).

    ``"auto"`` is ``"numba"`` when numba imports, unless ``FORMATION_MARL_BACKEND`` says
    otherwise; ``"numba"`` without numba is an ``ImportError``.
    """
    if requested == "auto":
        override = os.environ.get(BACKEND_VARIABLE, "auto")
        if override not in ("auto", "numba", "numpy"):
            raise ValueError(f"{BACKEND_VARIABLE} must be 'auto', 'numba' or 'numpy', got {override!r}")
        requested = override
    if requested == "auto":
        return "numba" if numba_available() else "numpy"
    if requested == "numba" and not numba_available():
        raise ImportError("backend='numba' needs numba: pip install 'formation-marl[fast]'")
    return requested


def numba_enabled() -> bool:
    """Whether array functions outside a simulator (the expert on an observation array) may
    take the compiled path: numba imports and ``FORMATION_MARL_BACKEND`` is not ``numpy``."""
    return numba_available() and os.environ.get(BACKEND_VARIABLE) != "numpy"
