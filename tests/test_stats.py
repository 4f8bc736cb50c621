"""Latency percentiles: keys, values on a known sample, rounding, empty input."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from common.stats import percentiles_ms

# 1, 2, ..., 101 ms: with linear interpolation the q-th percentile is (1 + q) ms.
EVENLY_SPACED_S = np.arange(1, 102) / 1e3


def test_no_durations_no_figures():
    assert percentiles_ms([]) == {}
    assert percentiles_ms(np.zeros(0), (50, 95, 99), with_max=True, digits=2) == {}


@pytest.mark.parametrize("quantiles", [(50, 99), (50, 90), (50, 95, 99), (99.9,)])
def test_percentiles_of_an_evenly_spaced_sample(quantiles):
    figures = percentiles_ms(EVENLY_SPACED_S, quantiles)
    assert list(figures) == [f"p{q:g}" for q in quantiles]
    for q in quantiles:
        assert figures[f"p{q:g}"] == pytest.approx(1 + q)


def test_max_comes_last_and_only_when_asked():
    assert "max" not in percentiles_ms(EVENLY_SPACED_S)
    figures = percentiles_ms(EVENLY_SPACED_S, (50, 99), with_max=True)
    assert list(figures)[-1] == "max"
    assert figures["max"] == pytest.approx(EVENLY_SPACED_S.max() * 1e3)


def test_digits_round_every_figure():
    seconds = EVENLY_SPACED_S / 3  # thirds of a millisecond: figures with endless decimals
    exact = percentiles_ms(seconds, (50, 99), with_max=True)
    rounded = percentiles_ms(seconds, (50, 99), with_max=True, digits=2)
    assert rounded == {key: round(value, 2) for key, value in exact.items()}
    assert rounded != exact


def test_any_iterable_of_seconds_gives_the_same_figures():
    as_array = percentiles_ms(EVENLY_SPACED_S, with_max=True)
    assert percentiles_ms(deque(EVENLY_SPACED_S.tolist()), with_max=True) == as_array
    assert percentiles_ms(iter(EVENLY_SPACED_S.tolist()), with_max=True) == as_array
