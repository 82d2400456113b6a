"""Summaries of repeated values (seeds of a run, replicates of a measurement), in their own unit."""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import pandas as pd


def sample_stats(values: Any) -> tuple[float, float, float, int]:
    """Mean, sd (ddof 1), standard error of the mean and count of the finite values, in the values'
    unit (sd and se NaN for a single value, everything NaN and n 0 for none)."""
    v = pd.to_numeric(pd.Series(values), errors="coerce").to_numpy(dtype=float)
    v = v[np.isfinite(v)]
    n = len(v)
    # Replicates that all read the same give sd 0 exactly, not the few 1e-18 of rounding, which would
    # pass for a measured scatter (`search.fill_measurement_noise` lends the seeds' to a 0).
    sd = (0.0 if v.max() == v.min() else float(v.std(ddof=1))) if n > 1 else math.nan
    return (float(v.mean()) if n else math.nan), sd, sd / math.sqrt(n) if n > 1 else math.nan, n


def pooled_variance(var: Any, dof: Any) -> tuple[np.ndarray | float, int]:
    """The variance of one value pooled over groups, in the values' unit squared: each group's sample
    variance `var` (... x groups) weighted by its degrees of freedom `dof` (groups; n - 1), over the
    groups with finite dof > 0; and the sum of those dof (counts: a whole number). NaN and 0 where no
    group has any. Leading axes of `var` are pooled apart (e.g. one per drawn data set)."""
    var = np.asarray(var, dtype=float)
    dof = np.asarray(dof, dtype=float)
    used = np.isfinite(dof) & (dof > 0)
    total = float(dof[used].sum())
    if total == 0:
        return (np.full(var.shape[:-1], math.nan) if var.ndim > 1 else math.nan), 0
    pooled = (var[..., used] * dof[used]).sum(axis=-1) / total
    return (pooled if pooled.ndim else float(pooled)), round(total)


def by_condition(frame: pd.DataFrame, conditions: Sequence[str]) -> Iterator[tuple[tuple[float, ...], pd.DataFrame]]:
    """The rows of `frame` at each condition, in sorted order: (the values of `conditions` as floats,
    those rows); with no conditions, one group of every row under the empty key."""
    if not conditions:
        yield (), frame
        return
    for key, part in frame.groupby(list(conditions), sort=True):
        yield tuple(float(k) for k in (key if isinstance(key, tuple) else (key,))), part
