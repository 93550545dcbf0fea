"""The chi-square quantile the FDI thresholds need, in plain Python.

`scipy.stats` costs over half a second to import, and every process would pay
it for one quantile per window length. The quantile is the root of the
regularised lower incomplete gamma function, P(k/2, x/2) = p, found by
bisection polished with Newton steps; P comes from its power series below
a + 1 and from its continued fraction (modified Lentz) above. Pinned to
`scipy.stats.chi2.ppf` in tests/test_fdi.py.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from fleettrack.core.types import FloatArray

_EPS = 1e-15
_TINY = 1e-300
_MAX_TERMS = 10_000


def _lower_gamma_series(a: float, x: float) -> float:
    """P(a, x) by its series: x^a e^-x / Gamma(a+1) * sum x^n / ((a+1)...(a+n))."""
    term = total = 1.0 / a
    ap = a
    for _ in range(_MAX_TERMS):
        ap += 1.0
        term *= x / ap
        total += term
        if abs(term) < abs(total) * _EPS:
            break
    return total * math.exp(-x + a * math.log(x) - math.lgamma(a))


def _upper_gamma_fraction(a: float, x: float) -> float:
    """Q(a, x) = 1 - P(a, x) by its continued fraction (modified Lentz)."""
    b = x + 1.0 - a
    c = 1.0 / _TINY
    d = 1.0 / b
    h = d
    for i in range(1, _MAX_TERMS):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = _TINY if abs(d) < _TINY else d
        c = b + an / c
        c = _TINY if abs(c) < _TINY else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < _EPS:
            break
    return h * math.exp(-x + a * math.log(x) - math.lgamma(a))


def _tails(x: float, dof: float) -> tuple[float, float]:
    """(P(X <= x), P(X > x)) for X chi-square with `dof` degrees of freedom; the one
    computed directly keeps its digits (the other is 1 minus it)."""
    if dof <= 0:
        raise ValueError(f"degrees of freedom must be > 0, got {dof}")
    if x <= 0.0:
        return 0.0, 1.0
    a, y = dof / 2.0, x / 2.0
    if y < a + 1.0:
        p = _lower_gamma_series(a, y)
        return p, 1.0 - p
    q = _upper_gamma_fraction(a, y)
    return 1.0 - q, q


def chi2_cdf(x: float, dof: float) -> float:
    """P(X <= x) for X chi-square with `dof` degrees of freedom."""
    return _tails(x, dof)[0]


def chi2_sf(x: float, dof: float) -> float:
    """P(X > x), accurate in the far tail where 1 - cdf would cancel."""
    return _tails(x, dof)[1]


def chi2_quantile(p: float, dof: float) -> float:
    """x with P(X <= x) = p (scipy's ``chi2.ppf(p, dof)``), to ~1e-12 relative."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if dof <= 0:
        raise ValueError(f"degrees of freedom must be > 0, got {dof}")
    # Solve in whichever tail is smaller, so that tiny tail masses keep their digits.
    upper = p > 0.5
    target = 1.0 - p if upper else p

    def miss(x: float) -> float:  # increasing in x either way
        return target - chi2_sf(x, dof) if upper else chi2_cdf(x, dof) - target

    # A bracket [lo, hi] with hi = 2 lo, grown or shrunk geometrically (tiny quantiles too).
    hi = max(1.0, dof)
    while miss(hi) < 0.0:
        hi *= 2.0
    lo = hi / 2.0
    while miss(lo) > 0.0 and lo > _TINY:
        lo, hi = lo / 2.0, lo
    x = 0.5 * (lo + hi)
    a = dof / 2.0
    for _ in range(200):
        f = miss(x)
        if f == 0.0:
            return x
        if f < 0.0:
            lo = x
        else:
            hi = x
        # Newton on the density; bisection when a step would leave the bracket.
        density = math.exp((a - 1.0) * math.log(x / 2.0) - x / 2.0 - math.lgamma(a)) / 2.0
        nxt = x - f / density if density > 0.0 else math.inf
        if not lo < nxt < hi:
            nxt = 0.5 * (lo + hi)
        if abs(nxt - x) <= 1e-15 * x or hi - lo <= 1e-15 * hi:
            return nxt
        x = nxt
    return x


class _Chi2:
    """The slice of ``scipy.stats.chi2`` the core uses, with the same call shape."""

    @staticmethod
    def ppf(q: float, df: ArrayLike) -> FloatArray:
        """Quantile at probability `q` for each degrees-of-freedom value in `df`."""
        dofs = np.asarray(df, dtype=float)
        out = np.fromiter((chi2_quantile(q, float(k)) for k in dofs.ravel()), float,
                          count=dofs.size)
        return out.reshape(dofs.shape)


chi2 = _Chi2()
"""Drop-in for ``from scipy.stats import chi2`` where only ``chi2.ppf`` is needed."""
