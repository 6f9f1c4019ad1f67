"""Student's t and the figures of a sample: mean, std, min, max and a 95 % confidence interval.

The t quantile is computed here (bisection on the t distribution's CDF, itself the regularised
incomplete beta function by its continued fraction, Numerical Recipes 6.4) so that the core
needs no scipy; ``tests/test_sweep_stats.py`` checks it against published table values.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache

CONFIDENCE = 0.95


def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of the incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 500):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b), 0 <= x <= 1."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(
        math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    )
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with ``df`` degrees of freedom (df > 0, not necessarily whole)."""
    tail = 0.5 * betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t > 0 else tail


@cache
def t_quantile(p: float, df: float) -> float:
    """The t with P(T <= t) = p, 0.5 <= p < 1, to about 1e-12."""
    if not 0.5 <= p < 1.0 or not df > 0:
        raise ValueError(f"t_quantile({p}, {df}): expected 0.5 <= p < 1 and df > 0")
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        lo, hi = hi, hi * 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class Stats:
    """A sample's figures; std (n - 1 in the denominator) and the interval are None below 2 values,
    everything but n is None for an empty sample."""

    n: int
    mean: float | None
    std: float | None
    min: float | None
    max: float | None
    ci95_low: float | None
    ci95_high: float | None

    FIELDS = ("n", "mean", "std", "min", "max", "ci95_low", "ci95_high")

    def as_dict(self) -> dict[str, float | int | None]:
        return {k: getattr(self, k) for k in self.FIELDS}


def mean_of(xs: Sequence[float]) -> float:
    """The correctly rounded sum (``math.fsum``) over n, held to [min, max], so that n equal
    values give that value: fsum of five 3.7416573867739413 is exact, but its division by 5
    rounds to 3.7416573867739418, above their max."""
    low, high = min(xs), max(xs)
    if low == high:
        return low
    return min(max(math.fsum(xs) / len(xs), low), high)


def describe(values: Sequence[float]) -> Stats:
    """mean, std, min, max and the 95 % CI of the mean, mean +- t(0.975, n - 1) std / sqrt(n).
    n equal values have their value as mean, std 0 and an interval of zero width at it."""
    xs = [float(v) for v in values]
    n = len(xs)
    if n == 0:
        return Stats(0, None, None, None, None, None, None)
    mean = mean_of(xs)
    if n == 1:
        return Stats(1, mean, None, xs[0], xs[0], None, None)
    std = math.sqrt(math.fsum((x - mean) ** 2 for x in xs) / (n - 1))
    half = t_quantile(0.5 + CONFIDENCE / 2.0, n - 1) * std / math.sqrt(n)
    return Stats(n, mean, std, min(xs), max(xs), mean - half, mean + half)


def welch(a: Stats, b: Stats) -> tuple[float | None, float | None, float | None]:
    """The difference of means b - a and its 95 % CI (Welch-Satterthwaite degrees of freedom);
    the interval is None when either sample has fewer than 2 values."""
    if a.mean is None or b.mean is None:
        return None, None, None
    diff = b.mean - a.mean
    if a.std is None or b.std is None:
        return diff, None, None
    va, vb = a.std**2 / a.n, b.std**2 / b.n
    if va + vb == 0.0:
        return diff, diff, diff
    df = (va + vb) ** 2 / ((va**2 / (a.n - 1) if va else 0.0) + (vb**2 / (b.n - 1) if vb else 0.0))
    half = t_quantile(0.5 + CONFIDENCE / 2.0, df) * math.sqrt(va + vb)
    return diff, diff - half, diff + half
