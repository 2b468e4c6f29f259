"""The placement query's stopping rule: one-sided Clopper-Pearson bounds judged at fixed looks (pure).

A candidate is judged only at the fixed sample counts of :func:`looks_for`; at a
look with ``stood`` of ``n`` samples, :func:`judge` says whether the cap's
estimate is already decided (exactly, or at one-sided level ``alpha``) or more
samples are needed. See docs/placement.md.
"""

from __future__ import annotations

import functools
import math

import numpy as np

FIRST_LOOKS = (10, 20, 30, 50, 75)


@functools.lru_cache(maxsize=65536)
def _binom_tail_ge(s: int, n: int, p: float) -> float:
    """P(X >= s) for X ~ Binomial(n, p)."""
    if s <= 0:
        return 1.0
    if s > n:
        return 0.0
    if p <= 0.0:
        return 0.0
    if p >= 1.0:
        return 1.0
    k = np.arange(s, n + 1)
    logpmf = (
        math.lgamma(n + 1) - np.array([math.lgamma(x + 1) + math.lgamma(n - x + 1) for x in k])
        + k * math.log(p) + (n - k) * math.log1p(-p)
    )
    return float(np.exp(logpmf).sum())


@functools.lru_cache(maxsize=65536)
def clopper_pearson(s: int, n: int, alpha: float) -> tuple[float, float]:
    """One-sided (1 - alpha) Clopper-Pearson bounds: (lower, upper) on p from s of n."""
    if n <= 0:
        return (0.0, 1.0)

    def solve(f, target: float) -> float:  # f increasing in p; find p with f(p) = target
        lo, hi = 0.0, 1.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if f(mid) < target:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    lower = 0.0 if s == 0 else (alpha ** (1.0 / n) if s == n else solve(lambda p: _binom_tail_ge(s, n, p), alpha))
    upper = 1.0 if s == n else (1.0 - alpha ** (1.0 / n) if s == 0 else solve(lambda p: _binom_tail_ge(s + 1, n, p), 1.0 - alpha))
    return (lower, upper)


def looks_for(cap: int, exhaustive: bool) -> tuple[int, ...]:
    """The fixed sample counts at which a candidate may be judged."""
    if exhaustive:
        return (cap,)
    looks = [v for v in FIRST_LOOKS if v < cap]
    v = looks[-1] * 2 if looks else cap
    while v < cap:
        looks.append(v)
        v *= 2
    looks.append(cap)
    return tuple(looks)


def stood_needed(threshold: float, cap: int) -> int:
    """Stood samples out of ``cap`` for the estimate to clear the threshold."""
    return max(0, math.ceil(threshold * cap - 1e-9))


def judge(stood: int, n: int, cap: int, threshold: float, alpha: float) -> str | None:
    """'above', 'below' or None (sample on), from ``stood`` of the first ``n`` samples."""
    need = stood_needed(threshold, cap)
    if stood >= need:
        return "above"  # even all falls in the rest leave the cap's estimate at or over the threshold
    if n - stood > cap - need:
        return "below"  # the cap's estimate can no longer reach the threshold
    if n >= cap:
        return "above" if stood >= need else "below"
    lower, upper = clopper_pearson(stood, n, alpha)
    if lower >= threshold:
        return "above"
    if upper < threshold:
        return "below"
    return None
