"""Optional compiled kernels: numba, installed by the ``fast`` extra (``pip install -e ".[fast]"``).

A kernel is a plain Python function written in the subset numba compiles (loops over small
arrays); :func:`kernel` returns it compiled, or ``None`` when numba is not installed or
``GTPSLAM_JIT=0`` is set. The NumPy code beside each kernel stays the reference: callers use
the kernel when there is one and the NumPy path otherwise, and the tests hold the two equal
on the same inputs. Compiled kernels are cached on disk (numba's ``cache=True``), so only the
first process on a machine pays the compilation.

Why a compiled kernel at all: where one step's work is a few dozen NumPy calls on arrays of a
few elements, the calls' overhead is the cost (``docs/speed.md`` has the profiles).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

try:  # the `fast` extra
    import numba
except ImportError:  # pragma: no cover - exercised in the venv without the extra
    numba = None

ENV_VAR = "GTPSLAM_JIT"


def enabled() -> bool:
    """Whether compiled kernels are in use: numba is installed and ``GTPSLAM_JIT`` is not ``0``."""
    return numba is not None and os.environ.get(ENV_VAR, "1") != "0"


def kernel(fn: Callable[..., Any], *, inline: bool = False) -> Callable[..., Any] | None:
    """``fn`` compiled by numba (nopython mode, cached on disk), or ``None`` if not :func:`enabled`.

    Compilation is lazy (at the first call), so importing a module that defines kernels costs
    nothing. ``fn`` itself stays callable as plain Python, which is what the tests compare against.
    ``inline``: for a helper that other kernels call in their inner loops, inlined into them (numba's
    ``inline="always"``, at the cost of a longer compilation): no per-call overhead of passing its
    arrays (about 5 % of the re-linearised windows' fused pass, :mod:`gtpslam_env.solver.lq`). Such a
    helper takes at most about 30 arguments: a longer call is compiled as ``f(*args)``, which numba
    does not inline.
    """
    if not enabled():
        return None
    return numba.njit(cache=True, nogil=True, **({"inline": "always"} if inline else {}))(fn)
