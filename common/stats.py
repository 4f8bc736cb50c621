"""Latency figures: percentiles of durations, in milliseconds.

The one place latency percentiles are computed (the agent's metrics and the benchmarks); each
caller names the figures in its own report format.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np


def percentiles_ms(
    seconds: Iterable[float] | np.ndarray,
    quantiles: Sequence[float] = (50, 99),
    *,
    with_max: bool = False,
    digits: int | None = None,
) -> dict[str, float]:
    """Percentiles (linear interpolation) of durations given in seconds, in ms.

    Keys ``"p50"``, ``"p99"``... in the order of ``quantiles``, then ``"max"`` when asked.
    ``digits`` rounds every figure (None: full precision). No durations, no figures: an empty
    dict, so that each report writes its own placeholder.
    """
    ms = np.asarray(seconds if isinstance(seconds, np.ndarray) else list(seconds)) * 1e3
    if ms.size == 0:
        return {}
    figures = {f"p{q:g}": float(np.percentile(ms, q)) for q in quantiles}
    if with_max:
        figures["max"] = float(ms.max())
    if digits is not None:
        figures = {key: round(value, digits) for key, value in figures.items()}
    return figures
