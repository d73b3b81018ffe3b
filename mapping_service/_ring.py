"""Ring helpers shared by the segmentation stages: cyclic neighbours and a compiled hypot.

:func:`hypot` is the compiled kernels' ``math.hypot``: numba lowers
``math.hypot`` to the C library's, which differs from CPython's in the last bit
for about 0.2 % of arguments, and the compiled whittling and ACD kernels must
give the interpreted algorithm's results bit for bit. CPython (3.10 and later)
computes ``hypot(x, y)`` as ``sqrt(x^2 + y^2)`` in doubled precision: both
arguments scaled by a power of two so the larger lies in [0.5, 1), each
square split exactly into a rounded part and its error (Veltkamp-Dekker
splitting, Dekker, Numer. Math. 18 (1971) 224-242), the squares summed with
Neumaier's compensated summation against an initial 1.0, and the square root
given one differential (Newton) correction (Borges, "An improved algorithm for
hypot(a, b)", arXiv:1904.09481, 2019). The same steps here give the same
double: tested equal to ``math.hypot`` on random arguments over the whole
exponent range (``tests/mapping_service/test_whittling.py``).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import types
from numba.extending import intrinsic

__all__ = ["ring_next", "ring_prev", "columns", "extent", "hypot", "insertion_sort", "norm2"]

# 2**27 + 1: splits a double into two halves of 26 bits whose products are exact.
_VELTKAMP = 134217729.0
_DBL_MIN = 2.2250738585072014e-308


def ring_next(a: np.ndarray) -> np.ndarray:
    """``a`` rotated by one element: ``a[1], ..., a[-1], a[0]`` (faster than np.roll)."""
    return np.concatenate((a[1:], a[:1]))


def ring_prev(a: np.ndarray) -> np.ndarray:
    """``a[-1], a[0], ..., a[-2]``."""
    return np.concatenate((a[-1:], a[:-1]))


@numba.njit(cache=True, inline="always")
def _exact_square(x: float) -> tuple[float, float]:
    """``x * x`` as ``hi + lo`` exactly (Dekker's product of Veltkamp halves)."""
    t = x * _VELTKAMP
    hi = t - (t - x)
    lo = x - hi
    p = hi * hi
    q = hi * lo + lo * hi
    z = p + q
    return z, p - z + q + lo * lo


@numba.njit(cache=True)
def columns(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The x and y columns of ``v`` (n, 2) as two contiguous arrays."""
    n = v.shape[0]
    xs = np.empty(n)
    ys = np.empty(n)
    for k in range(n):
        xs[k] = v[k, 0]
        ys[k] = v[k, 1]
    return xs, ys


@numba.njit(cache=True)
def extent(xs: np.ndarray, ys: np.ndarray) -> float:
    """``max(max(xs) - min(xs), max(ys) - min(ys))``."""
    x0 = x1 = xs[0]
    y0 = y1 = ys[0]
    for k in range(1, xs.shape[0]):
        x = xs[k]
        y = ys[k]
        if x > x1:
            x1 = x
        if x < x0:
            x0 = x
        if y > y1:
            y1 = y
        if y < y0:
            y0 = y
    dx = x1 - x0
    dy = y1 - y0
    return dy if dy > dx else dx


@numba.njit(cache=True)
def insertion_sort(a: np.ndarray, m: int) -> None:
    """Sort ``a[:m]`` ascending in place, by insertion (stable).

    For the few dozen values the kernels sort; compiles far faster than
    ``np.sort`` in numba.
    """
    for k in range(1, m):
        x = a[k]
        j = k
        while j > 0 and a[j - 1] > x:
            a[j] = a[j - 1]
            j -= 1
        a[j] = x


@numba.njit(cache=True)
def hypot(x: float, y: float) -> float:
    """``sqrt(x*x + y*y)`` equal to CPython's ``math.hypot(x, y)`` bit for bit (compiled).

    Examples
    --------
    >>> hypot(3.0, 4.0)
    5.0
    """
    x = abs(x)
    y = abs(y)
    mx = 0.0  # the largest magnitude, NaNs skipped (as CPython finds it)
    if x > mx:
        mx = x
    if y > mx:
        mx = y
    if math.isinf(mx):
        return mx
    if math.isnan(x) or math.isnan(y):
        return math.nan
    if mx == 0.0:
        return mx
    _, e = math.frexp(mx)
    post = 1.0
    if e < -1023:
        # Subnormal: ldexp(1, -e) would overflow; scale into the normal range first.
        x = x / _DBL_MIN
        y = y / _DBL_MIN
        _, e = math.frexp(x if x > y else y)
        post = _DBL_MIN
    scale = math.ldexp(1.0, -e)
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    ph, pl = _exact_square(x * scale)
    s = csum + ph
    frac2 += (csum - s) + ph
    csum = s
    frac1 += pl
    ph, pl = _exact_square(y * scale)
    s = csum + ph
    frac2 += (csum - s) + ph
    csum = s
    frac1 += pl
    h = math.sqrt(csum - 1.0 + (frac1 + frac2))
    ph, pl = _exact_square(h)
    ph = -ph
    pl = -pl
    s = csum + ph
    frac2 += (csum - s) + ph
    csum = s
    frac1 += pl
    h += (csum - 1.0 + (frac1 + frac2)) / (2.0 * h)
    return post * (h / scale)


@intrinsic
def _fma(typingctx, a, b, c):  # noqa: ARG001 (numba's intrinsic signature)
    """``a * b + c`` with one rounding (LLVM's fma: the instruction where the CPU has one)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # noqa: ARG001
        return builder.fma(*args)

    return sig, codegen


@numba.njit(cache=True)
def norm2(x: float, y: float) -> float:
    """``np.linalg.norm`` of the vector (x, y), bit for bit (compiled).

    NumPy computes the 2-norm of a 1-D array as ``sqrt(dot(v, v))`` and
    OpenBLAS's dot accumulates with fused multiply-adds, so the result is
    ``sqrt(fma(y, y, x * x))``, which differs from ``sqrt(x*x + y*y)`` in the
    last bit for about 8 % of vectors (tested against NumPy on random vectors).
    """
    return math.sqrt(_fma(y, y, x * x))
