"""Stats kernels equal numpy recomputations (property-based)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tacodata.dataset import stats
from tacodata.dataset.layout import QUANTILES

lengths_st = st.lists(st.integers(1, 12), min_size=1, max_size=6)


@settings(max_examples=60, deadline=None)
@given(lengths=lengths_st, dim=st.integers(1, 4), data=st.data())
def test_segment_stats_equal_numpy_per_episode(lengths, dim, data):
    n = sum(lengths)
    x = data.draw(hnp.arrays(np.float32, (n, dim), elements=st.floats(-1e3, 1e3, width=32)))
    out = stats.segment_stats(x, np.array(lengths))
    start = 0
    for e, ln in enumerate(lengths):
        seg = x[start:start + ln].astype(np.float64)
        np.testing.assert_allclose(out["mean"][e], seg.mean(axis=0), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(out["std"][e], seg.std(axis=0), rtol=1e-7, atol=1e-7)
        np.testing.assert_array_equal(out["min"][e], seg.min(axis=0))
        np.testing.assert_array_equal(out["max"][e], seg.max(axis=0))
        for name, q in QUANTILES.items():
            np.testing.assert_allclose(out[name][e], np.quantile(seg, q, axis=0), rtol=1e-9, atol=1e-9)
        assert out["count"][e, 0] == ln
        start += ln


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.uint8, st.integers(1, 400)))
def test_uint8_stats_equal_numpy(values):
    out = stats.uint8_stats(values)
    v = values.astype(np.float64)
    assert out["min"] == v.min() and out["max"] == v.max()
    assert np.isclose(out["mean"], v.mean()) and np.isclose(out["std"], v.std())
    for name, q in QUANTILES.items():
        assert np.isclose(out[name], np.quantile(v, q)), name


@settings(max_examples=40, deadline=None)
@given(lengths=lengths_st, data=st.data())
def test_aggregate_mean_std_equal_pooled(lengths, data):
    n = sum(lengths)
    x = data.draw(hnp.arrays(np.float64, (n, 2), elements=st.floats(-100, 100)))
    per = stats.segment_stats(x, np.array(lengths))
    episodes = [{k: v[e] for k, v in per.items()} for e in range(len(lengths))]
    agg = stats.aggregate(episodes)
    np.testing.assert_allclose(agg["mean"], x.mean(axis=0), atol=1e-9)
    np.testing.assert_allclose(agg["std"], x.std(axis=0), atol=1e-6)
    assert agg["count"][0] == n
    np.testing.assert_array_equal(agg["min"], x.min(axis=0))


def test_image_stats_shape_and_scale():
    frames = np.zeros((5, 8, 8, 3), np.uint8)
    frames[..., 1] = 255
    out = stats.image_stats(frames)
    assert out["mean"].shape == (3, 1, 1)
    assert out["mean"][:, 0, 0].tolist() == [0.0, 1.0, 0.0]
    assert out["count"].tolist() == [5]
