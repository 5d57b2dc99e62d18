"""The IDVM metrics on hand-computed cases, and their properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tacodata.errors import TacoError
from tacodata.stages import metrics as m

finite = st.floats(-10, 10, allow_nan=False, width=32)


def test_smooth_l1_by_hand():
    # |d| = 0.5 → 0.5·0.25 = 0.125 ; |d| = 2 → 2 − 0.5 = 1.5 ; mean 0.8125
    assert m.smooth_l1(np.array([0.5, -2.0]), np.zeros(2)) == pytest.approx(0.8125)
    assert m.smooth_l1(np.array([[1.0, 1.0]]), np.array([[1.0, 1.0]])) == 0.0
    # β = 2: |d| = 1 < 2 → 0.5·1/2 = 0.25
    assert m.smooth_l1(np.array([1.0]), np.array([0.0]), beta=2.0) == pytest.approx(0.25)
    with pytest.raises(TacoError):
        m.smooth_l1(np.zeros(0), np.zeros(0))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(finite, finite), min_size=1, max_size=30))
def test_smooth_l1_matches_torch(pairs):
    import torch

    a, b = np.array(pairs, dtype=np.float32).T
    want = float(torch.nn.functional.smooth_l1_loss(torch.from_numpy(a).double(), torch.from_numpy(b).double()))
    assert m.smooth_l1(a, b) == pytest.approx(want, rel=1e-9, abs=1e-12)


def test_ranks_and_spearman_by_hand():
    assert m.rankdata(np.array([3, 1, 3, 2])).tolist() == [3.5, 1.0, 3.5, 2.0]
    # ranks differ by d = (0, 1, 1, 0): ρ = 1 − 6·Σd² / (n(n²−1)) = 1 − 12/60 = 0.8
    assert m.spearman(np.array([1, 3, 2, 4]), np.arange(4)) == pytest.approx(0.8)
    assert m.spearman(np.array([5.0, 4, 3, 2]), np.arange(4)) == pytest.approx(-1.0)
    assert m.spearman(np.exp(np.arange(6.0)), np.arange(6)) == pytest.approx(1.0)  # ranks only
    assert m.spearman(np.ones(5), np.arange(5)) == 0.0  # no order information
    # with a tie: x ranks (1, 2.5, 2.5, 4) against (1, 2, 3, 4): ρ = 4.5 / sqrt(4.5·5) = 0.9487
    assert m.spearman(np.array([0.0, 1, 1, 2]), np.arange(4)) == pytest.approx(4.5 / np.sqrt(4.5 * 5))
    with pytest.raises(TacoError):
        m.spearman(np.zeros(3), np.zeros(4))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-50, 50), min_size=2, max_size=40))  # integers: 3x + 1 keeps every tie and order
def test_spearman_properties(xs):
    x = np.array(xs, dtype=np.float64)
    t = np.arange(len(x))
    r = m.spearman(x, t)
    assert -1 - 1e-12 <= r <= 1 + 1e-12
    assert m.spearman(-x, t) == pytest.approx(-r, abs=1e-12)
    assert m.spearman(3 * x + 1, t) == pytest.approx(r, abs=1e-12)  # invariant to monotone maps


def test_voc_averages_episodes():
    assert m.voc([np.arange(5.0), np.arange(5.0)[::-1]]) == pytest.approx(0.0)
    assert m.voc([np.array([0, 0.2, 0.1, 0.5]), np.arange(3.0)]) == pytest.approx((0.8 + 1.0) / 2)
    with pytest.raises(TacoError, match="no successful episode"):
        m.voc([])


def test_auroc_by_hand():
    # pairs: .9>.5 → 1, .9>.4 → 1, .4<.5 → 0, .4=.4 → .5 ; 2.5 / 4
    assert m.auroc([0.9, 0.4], [0.5, 0.4]) == pytest.approx(0.625)
    assert m.auroc([1.0], [0.0, -1.0]) == 1.0
    assert m.auroc([0.0], [1.0]) == 0.0
    with pytest.raises(TacoError, match="successful and failed"):
        m.auroc([], [0.3])


@settings(max_examples=60, deadline=None)
@given(st.lists(finite, min_size=1, max_size=12), st.lists(finite, min_size=1, max_size=12))
def test_auroc_is_the_mann_whitney_statistic(pos, neg):
    # U from the average ranks of the pooled scores: (R⁺ − n⁺(n⁺+1)/2) / (n⁺ n⁻)
    ranks = m.rankdata(np.array(pos + neg, dtype=np.float64))
    u = ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2
    assert m.auroc(pos, neg) == pytest.approx(u / (len(pos) * len(neg)))
    assert m.auroc(pos, neg) + m.auroc(neg, pos) == pytest.approx(1.0)


def test_trajectory_score_is_the_tail_mean():
    assert m.trajectory_score(np.array([0.0, 1, 2, 3, 4, 5]), tail=2) == pytest.approx(4.5)
    assert m.trajectory_score(np.array([0.7]), tail=5) == pytest.approx(0.7)
    with pytest.raises(TacoError):
        m.trajectory_score(np.array([1.0]), tail=0)


def test_detected_onset_and_fpl_by_hand():
    # rises by 0.1 to frame 3, then stalls: gain over Δ=2 is < 0.01 from t = 3 on
    p = np.array([0.0, 0.1, 0.2, 0.3, 0.3, 0.3, 0.3, 0.3])
    assert m.detected_onset(p, window=2, eps=0.01) == 3
    falling = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, -0.5, -0.5])  # gain at t=4: −0.9
    assert m.detected_onset(falling, window=2, eps=0.01) == 4
    rising = np.linspace(0, 1, 8)
    assert m.detected_onset(rising, window=2, eps=0.01) == -1
    # hits: |3 − 4| ≤ 1 ; |4 − 6| > 1 ; the rising episode has no t* (a miss)
    assert m.fpl([p, falling, rising], [4, 6, 5], window=2, eps=0.01, tolerance=1) == pytest.approx(1 / 3)
    assert m.fpl([p, falling, rising], [4, 6, 5], window=2, eps=0.01, tolerance=2) == pytest.approx(2 / 3)
    with pytest.raises(TacoError, match="no failed episode"):
        m.fpl([], [], window=2, eps=0.01, tolerance=1)
    with pytest.raises(TacoError, match="tolerance"):
        m.fpl([p], [3], window=2, eps=0.01, tolerance=-1)
