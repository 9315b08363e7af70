r"""Confidence intervals for the evaluation protocol (95 % by default).

Success rates use the **Wilson score interval**: for ``s`` successes in
``n`` trials, ``p = s / n`` and ``z`` the normal quantile (1.96 for 95 %),

.. math::

    \frac{p + \frac{z^2}{2n} \pm z \sqrt{\frac{p(1-p)}{n} + \frac{z^2}{4n^2}}}{1 + \frac{z^2}{n}}

which, unlike the normal (Wald) interval, stays inside [0, 1] and does not
collapse to a point at ``p = 0`` or ``p = 1`` (16 successes in 16 trials
still leaves [0.806, 1]).

Means (completion time, fractional credit, interventions per trial) use
**Student's t interval**, ``mean +- t_{n-1, 1-a/2} s / sqrt(n)`` with the
sample standard deviation ``s``. With fewer than two values there is no
spread to estimate: the interval is ``None``. For bounded quantities such as
credit the interval is clipped to the quantity's range.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

from scipy import stats as _stats

from cortex_sdk.errors import ConfigError

CONFIDENCE = 0.95


@dataclasses.dataclass(frozen=True)
class Estimate:
    """A point estimate with its confidence interval (``low``/``high`` None when it cannot be estimated)."""

    value: float | None
    low: float | None
    high: float | None
    n: int
    method: str

    def to_dict(self, digits: int = 4) -> dict[str, Any]:
        r = (lambda x: None if x is None else round(float(x), digits))
        return {"value": r(self.value), "low": r(self.low), "high": r(self.high), "n": self.n, "method": self.method}


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ConfigError(f"confidence = {confidence} must lie strictly between 0 and 1, e.g. 0.95")


def wilson_interval(successes: int, trials: int, confidence: float = CONFIDENCE) -> Estimate:
    """Wilson score interval of a success rate (module docstring)."""
    _check_confidence(confidence)
    if trials < 0 or successes < 0 or successes > trials:
        raise ConfigError(f"wilson_interval needs 0 <= successes <= trials, got {successes} of {trials}")
    if trials == 0:
        return Estimate(None, None, None, 0, "wilson")
    z = float(_stats.norm.ppf(0.5 + confidence / 2.0))
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return Estimate(p, max(0.0, centre - half), min(1.0, centre + half), trials, "wilson")


def mean_interval(values: Sequence[float], confidence: float = CONFIDENCE,
                  bounds: tuple[float, float] | None = None) -> Estimate:
    """Student-t interval of a mean; ``bounds`` clips it to a quantity's range (module docstring)."""
    _check_confidence(confidence)
    xs = [float(v) for v in values]
    if any(not math.isfinite(v) for v in xs):
        raise ConfigError(f"mean_interval got a non-finite value in {xs}")
    n = len(xs)
    if n == 0:
        return Estimate(None, None, None, 0, "t")
    mean = sum(xs) / n
    if n < 2:
        return Estimate(mean, None, None, 1, "t")
    sd = math.sqrt(sum((v - mean) ** 2 for v in xs) / (n - 1))
    half = float(_stats.t.ppf(0.5 + confidence / 2.0, n - 1)) * sd / math.sqrt(n)
    low, high = mean - half, mean + half
    if bounds is not None:
        low, high = max(bounds[0], low), min(bounds[1], high)
    return Estimate(mean, low, high, n, "t")
