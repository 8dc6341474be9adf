"""daemon.timing: log-binned histograms against a naive numpy version."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from daemon import timing
from daemon.timing import Histogram, N_BINS, PER_DECADE, bin_edges

RES = 10 ** (1 / PER_DECADE)    # relative bin width


def naive_bins(x):
    """Reference binning with numpy: bin i covers [edge[i-1], edge[i])."""
    edges = bin_edges()[:-1]            # finite upper edges of bins 0..N-2
    x = np.asarray(x, dtype=np.float64)
    b = np.searchsorted(edges, x, side="right")
    b[np.isnan(x)] = 0
    return np.bincount(b, minlength=N_BINS)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(min_value=0, max_value=1e11) | st.just(float("nan")), min_size=1, max_size=300))
def test_bins_equal_naive_numpy(xs):
    h = Histogram()
    for x in xs:
        h.add(x)
    ref = naive_bins(xs)
    # float rounding of log10 at an exact bin edge may move a value by one bin
    diff = h.counts - ref
    assert h.counts.sum() == len(xs)
    assert np.abs(diff).sum() <= 2 * sum(1 for x in xs if x > 0 and
                                         abs(math.log10(x) * PER_DECADE - round(math.log10(x) * PER_DECADE)) < 1e-6)
    finite = [x for x in xs if not math.isnan(x)]
    if finite:
        assert h.stats[timing.S_MAX] == max(finite)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31), st.floats(2.0, 6.0), st.floats(0.1, 2.0))
def test_percentiles_within_one_bin_of_numpy(seed, mu_log10, sigma):
    rng = np.random.default_rng(seed)
    x = 10 ** rng.normal(mu_log10, sigma, size=5000)
    h = Histogram()
    for v in x:
        h.add(v)
    p50, p99, p999 = h.percentiles()
    for est, q in ((p50, 50), (p99, 99), (p999, 99.9)):
        # the q-quantile: smallest sample with at least q·n samples at or below it
        true = np.sort(x)[math.ceil(round(q / 100 * len(x), 9)) - 1]
        assert true <= est * (1 + 1e-9), (q, true, est)
        # at most one bin above; below 100 ns everything is the underflow bin (edge 100 ns)
        if true >= timing.HI_NS:      # overflow bin (>= 10 s): reported as the exact max
            assert est == x.max()
        else:
            assert est <= max(true, timing.LO_NS) * RES * (1 + 1e-9), (q, true, est)
    assert h.summary_us()["max"] == round(x.max() / 1000, 2)


def test_summary_empty_and_clear():
    h = Histogram()
    assert h.summary_us() == {"p50": None, "p99": None, "p999": None, "max": None}
    h.add(5000.0)
    assert h.summary_us()["p50"] == 5.0 and h.count == 1
    h.clear()
    assert h.count == 0 and h.counts.sum() == 0


def test_extremes_go_to_under_and_overflow():
    h = Histogram()
    for x in (0.0, -5.0, float("nan"), 1e15, float("inf")):
        h.add(x)
    assert h.counts[0] == 3 and h.counts[-1] == 2


def test_histogram_over_foreign_arrays_and_shape_checks():
    c = np.zeros(N_BINS, np.int64)
    s = np.zeros(timing.N_STATS, np.float64)
    h = Histogram(c, s)
    h.add(1e6)
    assert c.sum() == 1 and s[timing.S_COUNT] == 1
    with pytest.raises(ValueError, match="int64"):
        Histogram(np.zeros(3, np.int64), s)
    with pytest.raises(ValueError, match="float64"):
        Histogram(c, np.zeros(2))
