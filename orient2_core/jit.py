"""Compiling hot loops: numba's ``njit`` where numba is installed, else the same function run as plain Python.

The filter and sensor kernels are scalar loops written for numba. Where numba is missing — Blender's bundled
Python has numpy but not numba, and the add-on's zip bundles only pure-Python wheels — the identical code runs
uncompiled: the same results, about a hundred times slower, still fast enough for a few live devices.
``COMPILED`` says which one is in use.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["COMPILED", "njit"]

try:
    from numba import njit
except ImportError as exc:  # pragma: no cover - exercised by tests/test_jit.py in a subprocess without numba
    COMPILED = False
    if exc.name != "numba":  # numba is there but broken (a missing dependency, a mismatched numpy): say so
        import warnings

        warnings.warn(f"numba is installed but cannot be imported ({exc}); the filter and sensor kernels run as "
                      "plain Python, about a hundred times slower", RuntimeWarning, stacklevel=2)

    def njit(*args: Any, **_options: Any) -> Any:
        """Stand-in for ``numba.njit``: ``@njit`` and ``@njit(...)`` both return the function unchanged."""
        if len(args) == 1 and callable(args[0]):
            return args[0]

        def decorate(func: Callable[..., Any]) -> Callable[..., Any]:
            return func

        return decorate
else:
    COMPILED = True
