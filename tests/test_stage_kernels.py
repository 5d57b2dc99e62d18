"""The annotate, anchor and label kernels: properties and hand-worked cases from the paper."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tacodata.errors import TacoError
from tacodata.stages.anchor import candidate_set, select_anchors
from tacodata.stages.annotate import EpisodeKeyframes, check_episode, progress_target
from tacodata.stages.label import advantage_labels, cap_corrections, parse_ratio


@st.composite
def annotated(draw):
    subtasks = draw(st.integers(1, 5))
    length = draw(st.integers(subtasks + 2, 80))
    n_kf = draw(st.integers(1, subtasks))
    frames = sorted(draw(st.lists(st.integers(1, length - 1), min_size=n_kf, max_size=n_kf, unique=True)))
    values = [j / subtasks for j in range(1, n_kf + 1)]
    return length, frames, values


# ---- annotate ---------------------------------------------------------------------------------------
@settings(max_examples=150, deadline=None)
@given(annotated())
def test_progress_exact_at_keyframes_linear_between_held_after(case):
    length, frames, values = case
    p = progress_target(length, frames, values).astype(np.float64)
    assert p[0] == 0
    for k, v in zip(frames, values, strict=True):
        assert p[k] == pytest.approx(v, abs=1e-6)
    knots = [0, *frames]
    vals = [0.0, *values]
    for a, va, b, vb in zip(knots, vals, knots[1:], vals[1:], strict=False):
        t = np.arange(a, b + 1)
        np.testing.assert_allclose(p[a:b + 1], va + (vb - va) * (t - a) / (b - a), atol=1e-6)
    assert (p[frames[-1]:] == pytest.approx(values[-1], abs=1e-6))


@settings(max_examples=150, deadline=None)
@given(annotated(), st.data())
def test_failure_flips_sign_from_onset(case, data):
    length, frames, values = case
    onset = data.draw(st.integers(0, length - 1))
    plain = progress_target(length, frames, values)
    signed = progress_target(length, frames, values, "failure", onset)
    np.testing.assert_array_equal(signed[:onset], plain[:onset])
    np.testing.assert_array_equal(signed[onset:], -plain[onset:])


def test_golden_paper_example():
    """CONTRACT §4's example: 2 subtasks; success keyframes [40, 95]; failure [38] with onset 70."""
    ok = progress_target(120, [40, 95], [0.5, 1.0])
    assert ok[20] == pytest.approx(0.25) and ok[40] == pytest.approx(0.5)
    assert ok[67] == pytest.approx(0.5 + 0.5 * 27 / 55) and ok[95] == 1 and ok[119] == 1
    bad = progress_target(100, [38], [0.5], "failure", 70)
    assert bad[19] == pytest.approx(0.25) and bad[69] == pytest.approx(0.5)
    assert bad[70] == pytest.approx(-0.5) and bad[99] == pytest.approx(-0.5)


def test_explicit_values():
    p = progress_target(10, [4, 8], [0.2, 0.9])
    assert p[2] == pytest.approx(0.1) and p[6] == pytest.approx(0.55) and p[9] == pytest.approx(0.9)


@pytest.mark.parametrize(("ek", "length", "message"), [
    (EpisodeKeyframes(3, "success", (40, 30), (0.5, 1.0)), 100, "strictly increasing"),
    (EpisodeKeyframes(3, "success", (40, 40), (0.5, 1.0)), 100, "strictly increasing"),
    (EpisodeKeyframes(3, "success", (40, 100), (0.5, 1.0)), 100, "outside the episode"),
    (EpisodeKeyframes(3, "success", (0, 50), (0.5, 1.0)), 100, "after frame 0"),
    (EpisodeKeyframes(3, "success", (40,), (0.5,)), 100, "must reach progress 1"),
    (EpisodeKeyframes(3, "success", (40, 60), (0.5, 1.0), 50), 100, "cannot have a failure_onset"),
    (EpisodeKeyframes(3, "failure", (40,), (0.5,)), 100, "needs a failure_onset"),
    (EpisodeKeyframes(3, "failure", (40,), (0.5,), 100), 100, "failure_onset 100 is outside"),
    (EpisodeKeyframes(3, "success", (10, 20, 30), (1 / 3, 2 / 3, 1.0)), 100, "3 keyframes for 2 subtasks"),
    (EpisodeKeyframes(3, "success", (10, 20), (0.7, 0.6)), 100, "must not decrease"),
    (EpisodeKeyframes(3, "success", (), ()), 100, "at least one keyframe"),
    (EpisodeKeyframes(3, "unknown", (10, 20), (0.5, 1.0)), 100, "outcome must be success or failure"),
])
def test_every_rule_names_episode_and_rule(ek, length, message):
    with pytest.raises(TacoError, match=message) as info:
        check_episode(ek, length, 2, "kf.json")
    assert "kf.json: episode 3" in str(info.value)


# ---- anchor -------------------------------------------------------------------------------------------
progress_st = st.lists(st.floats(-1, 1, allow_nan=False, width=32), min_size=1, max_size=60)


@settings(max_examples=200, deadline=None)
@given(progress_st, st.integers(1, 8), st.floats(-0.2, 0.2), st.integers(1, 12))
def test_anchor_properties(p, window, eps, n):
    p = np.asarray(p, dtype=np.float32)
    a = candidate_set(p, window, eps)
    brute = [t for t in range(len(p)) if t + window <= len(p) - 1 and float(p[t + window]) - float(p[t]) < eps]
    assert a.tolist() == brute
    kept = select_anchors(a, n)
    assert set(kept.tolist()) <= set(a.tolist())
    assert len(kept) == min(n, len(a)) and len(set(kept.tolist())) == len(kept)
    if len(a):
        assert kept.min() == a.min()  # t* is always kept
        assert (kept + window <= len(p) - 1).all()  # terminal states masked


def test_anchor_golden_stall():
    """Progress rises 0.1/frame to frame 10, stalls to 15, then falls: Δ=2, ε=0.05."""
    p = np.concatenate([np.arange(11) * 0.1, np.full(5, 1.0), 1.0 - 0.2 * np.arange(1, 6)])
    a = candidate_set(p, 2, 0.05)
    # t=9: p[11]-p[9] = 1.0-0.9 = 0.1 (no); t=10.. stalls or falls
    assert a.tolist() == list(range(10, 19))
    assert select_anchors(a, 3).tolist() == [10, 14, 18]  # t*, then the farthest, then the middle


def test_anchor_spread_prefers_far_frames():
    a = np.array([5, 6, 7, 8, 40, 41, 90])
    # t* = 5, then 90 (farthest), then 41 (36 frames from the nearest chosen, against 40's 35)
    assert select_anchors(a, 3).tolist() == [5, 41, 90]
    # a tie (two frames equally far from every chosen one) goes to the earliest
    assert select_anchors(np.array([0, 10, 20]), 2).tolist() == [0, 20]
    assert select_anchors(np.array([0, 4, 6, 10]), 3).tolist() == [0, 4, 10]


def test_anchor_rejects_bad_parameters():
    with pytest.raises(TacoError, match="window"):
        candidate_set(np.zeros(5), 0, 0.0)
    with pytest.raises(TacoError, match="max-anchors"):
        select_anchors(np.arange(3), 0)


def test_short_episode_has_no_candidates():
    assert candidate_set(np.zeros(3), 3, 1.0).tolist() == []
    assert candidate_set(np.zeros(4), 3, 1.0).tolist() == [0]


# ---- label --------------------------------------------------------------------------------------------
@settings(max_examples=100, deadline=None)
@given(st.integers(1, 100), st.data())
def test_label_counts(length, data):
    onset = data.draw(st.integers(-1, length - 1))
    y = advantage_labels(length, "rollout", "failure", onset)
    assert y.dtype == np.int64 and set(np.unique(y)) <= {0, 1}
    assert int(y.sum()) == (onset if onset >= 0 else 0)
    if onset >= 0:
        assert (y[:onset] == 1).all() and (y[onset:] == 0).all()
    for source, outcome in (("demo", "success"), ("rollout", "success"), ("imagined", "unknown")):
        assert int(advantage_labels(length, source, outcome).sum()) == length
    # before_onset 0: the whole failed rollout is negative; nothing else changes
    assert int(advantage_labels(length, "rollout", "failure", onset, before_onset=0).sum()) == 0
    assert int(advantage_labels(length, "rollout", "success", onset, before_onset=0).sum()) == length


def test_label_unknown_outcome_is_an_error():
    with pytest.raises(TacoError, match="annotate"):
        advantage_labels(5, "rollout", "unknown")


def test_ratio_cap_is_reproducible_and_respects_budget():
    lengths = np.array([49] * 20)
    a = cap_corrections(lengths, 300, 2.0, seed=1)
    b = cap_corrections(lengths, 300, 2.0, seed=1)
    assert a.tolist() == b.tolist() and len(a) == 12  # 12 × 49 = 588 ≤ 600
    assert lengths[a].sum() <= 600
    assert cap_corrections(lengths, 300, 2.0, seed=2).tolist() != a.tolist()
    assert len(cap_corrections(lengths, 300, 0.0, seed=1)) == 0
    assert parse_ratio("1:3") == 3.0 and parse_ratio("2:1") == 0.5
    for bad in ("3", "a:b", "0:1", "1:-1"):
        with pytest.raises(TacoError, match="ratio"):
            parse_ratio(bad)
