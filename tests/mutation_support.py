"""A pytest plugin for the mutation runs only (``pyproject.toml`` ``[tool.mutmut]``,
docs/reliability.md): it hides numba and forces the numpy backend.

mutmut wraps every function of the mutated modules in a trampoline (a closure), and
:mod:`formation_marl.fused` rebuilds the formula functions from their code objects to
compile them, which a closure does not allow; without numba that module compiles nothing
and the numpy path, which calls the same formula functions, is what the tests run.
"""

import os
import sys

# `import numba` raises ImportError from here on (formation_marl.fused treats numba as absent).
sys.modules["numba"] = None  # type: ignore[assignment]
os.environ["FORMATION_MARL_BACKEND"] = "numpy"
