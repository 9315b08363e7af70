"""Confidence intervals of the evaluation protocol on inputs with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cortex_sdk.errors import ConfigError
from cortex_sdk.evaluation import mean_interval, wilson_interval


def test_wilson_matches_closed_form_values():
    # 16 of 16 (the paper's trial count): the interval does not collapse onto 1.
    est = wilson_interval(16, 16)
    assert est.value == 1.0
    assert est.low == pytest.approx(0.8064, abs=1e-4)
    assert est.high == 1.0
    # 8 of 10: the textbook Wilson interval (0.4902, 0.9433).
    est = wilson_interval(8, 10)
    assert (est.low, est.high) == (pytest.approx(0.4902, abs=1e-4), pytest.approx(0.9433, abs=1e-4))
    # 0 of 5 mirrors 5 of 5.
    lo0, hi0 = wilson_interval(0, 5).low, wilson_interval(0, 5).high
    lo5, hi5 = wilson_interval(5, 5).low, wilson_interval(5, 5).high
    assert lo0 == 0.0 and hi5 == 1.0 and hi0 == pytest.approx(1.0 - lo5)
    # 90 % is narrower than 95 %.
    assert wilson_interval(8, 10, 0.90).high < wilson_interval(8, 10).high


def test_wilson_covers_the_true_rate_about_95_percent_of_the_time():
    rng = np.random.default_rng(0)
    p, n, draws = 0.7, 16, 2000
    hits = sum(1 for s in rng.binomial(n, p, draws) if wilson_interval(int(s), n).low <= p <= wilson_interval(int(s), n).high)
    assert 0.92 <= hits / draws <= 0.99


def test_t_interval_known_values_and_bounds():
    est = mean_interval([1, 2, 3, 4, 5])
    half = 2.776445 * math.sqrt(2.5) / math.sqrt(5)  # t_{4, 0.975} * s / sqrt(n)
    assert est.value == 3.0
    assert (est.low, est.high) == (pytest.approx(3 - half, abs=1e-5), pytest.approx(3 + half, abs=1e-5))
    clipped = mean_interval([0.0, 1.0, 1.0], bounds=(0.0, 1.0))
    assert clipped.high == 1.0 and clipped.low >= 0.0
    one = mean_interval([4.2])
    assert one.value == 4.2 and one.low is None and one.high is None
    assert mean_interval([]).value is None


def test_bad_inputs_raise_typed_errors():
    with pytest.raises(ConfigError, match="successes <= trials"):
        wilson_interval(5, 3)
    with pytest.raises(ConfigError, match="between 0 and 1"):
        wilson_interval(1, 2, confidence=95)
    with pytest.raises(ConfigError, match="non-finite"):
        mean_interval([1.0, float("nan")])
