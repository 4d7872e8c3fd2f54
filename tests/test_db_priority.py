"""The survivor priority score: ordering of its terms, bounds, unknowns, smoothing and alerts."""

from __future__ import annotations

import numpy as np
import pytest

from services.common.codec import EMOTIONS
from services.common.config import ConfigError
from services.db.priority import (
    DISTRESS,
    PriorityConfig,
    alerts_due,
    distress,
    dominant,
    immobile,
    nearest_severe,
    priority,
    smooth_emotion,
    terms,
)

CFG = PriorityConfig()
K = len(EMOTIONS)


def onehot(*names: str) -> np.ndarray:
    e = np.zeros((len(names), K))
    for i, n in enumerate(names):
        e[i, EMOTIONS.index(n)] = 1.0
    return e


def score(emotion=None, since=0.0, imm=False, dist=np.inf, n=1, cfg=CFG) -> np.ndarray:
    emotion = onehot(*["neutral"] * n) if emotion is None else emotion
    return priority(emotion, np.full(n, since), np.full(n, imm), np.full(n, dist), cfg)


def test_distressed_emotions_rank_fear_sad_angry_above_neutral_and_happy():
    p = score(onehot("fear", "sad", "angry", "disgust", "surprise", "neutral", "happy"), n=7)
    assert np.all(np.diff(p) < 0), p
    assert all(DISTRESS[e] > DISTRESS["neutral"] for e in ("fear", "sad", "angry", "disgust", "surprise"))


def test_distress_is_the_expectation_of_renormalised_scores():
    e = np.zeros((1, K))
    e[0, EMOTIONS.index("fear")], e[0, EMOTIONS.index("happy")] = 3.0, 1.0  # not normalised
    assert distress(e)[0] == pytest.approx(0.75)


def test_longer_since_last_seen_ranks_higher_and_saturates():
    p = np.array([score(since=s)[0] for s in (0, 60, 300, 3000, 1e9)])
    assert np.all(np.diff(p) > 0)
    assert p[-1] == pytest.approx(p[0] + CFG.w_stale)
    assert score(since=-50.0)[0] == p[0]  # a clock skew does not lower the score


def test_immobile_ranks_higher():
    assert score(imm=True)[0] == pytest.approx(score(imm=False)[0] + CFG.w_immobile)


def test_immobile_needs_the_time_and_the_stillness():
    first, last = np.array([0.0, 0.0, 0.0, 0.0]), np.array([60.0, 59.0, 120.0, 120.0])
    disp = np.array([1.0, 0.1, 1.5, np.nan])
    assert immobile(first, last, disp, CFG).tolist() == [True, False, False, False]


def test_nearness_to_severe_damage_ranks_higher_and_no_damage_adds_nothing():
    p = np.array([score(dist=d)[0] for d in (0.0, 2.0, 10.0, 100.0)])
    assert np.all(np.diff(p) < 0)
    assert p[0] == pytest.approx(score()[0] + CFG.w_damage)
    assert score(dist=np.nan)[0] == score(dist=np.inf)[0] == pytest.approx(CFG.w_emotion * DISTRESS["neutral"])


def test_nearest_severe_matches_brute_force_across_blocks(monkeypatch):
    from services.db import priority as mod
    monkeypatch.setattr(mod, "_CHUNK_PAIRS", 50)
    rng = np.random.default_rng(0)
    pos, sev = rng.uniform(0, 100, (37, 2)), rng.uniform(0, 100, (11, 2))
    brute = np.array([min(np.hypot(*(p - s)) for s in sev) for p in pos])
    np.testing.assert_allclose(nearest_severe(pos, sev), brute, rtol=1e-12)
    assert np.isinf(nearest_severe(pos, np.zeros((0, 2)))).all()
    assert nearest_severe(np.zeros((0, 2)), sev).shape == (0,)


def test_priority_stays_in_bounds_for_random_inputs():
    rng = np.random.default_rng(1)
    n = 10_000
    emo = rng.random((n, K)) ** 3
    emo[rng.random(n) < 0.1] = np.nan
    emo[rng.random(n) < 0.1] = 0.0
    for cfg in (CFG, PriorityConfig(w_emotion=1.0, w_stale=0.0, w_immobile=0.0, w_damage=0.0),
                PriorityConfig(w_emotion=0.0, w_stale=0.5, w_immobile=0.25, w_damage=0.25)):
        p = priority(emo, rng.normal(200, 400, n), rng.random(n) < 0.5, rng.exponential(5, n), cfg)
        assert p.shape == (n,) and np.all((p >= 0) & (p <= 1))
    worst = score(onehot("fear"), since=1e12, imm=True, dist=0.0)
    assert worst[0] == pytest.approx(1.0)
    assert score(onehot("happy"))[0] == 0.0


def test_unknown_emotion_counts_as_neutral():
    unknown = np.vstack([np.zeros(K), np.full(K, np.nan)])
    np.testing.assert_array_equal(distress(unknown), distress(onehot("neutral", "neutral")))
    assert score(unknown, n=2).tolist() == score(n=2).tolist()


def test_emotion_alone_does_not_alert_but_with_a_second_sign_it_does():
    assert not alerts_due(score(onehot("fear")), CFG)[0]
    assert alerts_due(score(onehot("fear"), imm=True), CFG)[0]


def test_alerts_due_is_at_or_above_the_threshold():
    cfg = PriorityConfig(alert_threshold=0.3)
    assert alerts_due(np.array([0.0, 0.29, 0.3, 0.31, 1.0]), cfg).tolist() == [False, False, True, True, True]


def test_smoothing_blends_known_emotions_and_replaces_unknown_ones():
    cfg = PriorityConfig(emotion_smoothing=0.25)
    old = np.vstack([onehot("fear"), np.full((1, K), np.nan), np.zeros((1, K)), onehot("sad")])
    new = np.vstack([onehot("happy"), onehot("angry"), onehot("surprise"), np.full((1, K), np.nan)])
    out = smooth_emotion(old, new, cfg)
    np.testing.assert_allclose(out[0], 0.75 * onehot("fear")[0] + 0.25 * onehot("happy")[0])
    np.testing.assert_array_equal(out[1:3], new[1:3])  # first scores replace an unknown emotion
    np.testing.assert_array_equal(out[3], onehot("sad")[0])  # unknown scores keep the old emotion
    np.testing.assert_array_equal(smooth_emotion(None, new[:2], cfg), new[:2])


def test_repeated_smoothing_converges_to_the_new_emotion():
    e = onehot("happy")
    for _ in range(30):
        e = smooth_emotion(e, onehot("fear"), CFG)
    assert dominant(e)[0] == "fear" and distress(e)[0] == pytest.approx(1.0, abs=1e-6)


def test_dominant_names_the_argmax_or_unknown():
    e = np.vstack([onehot("sad"), np.zeros((1, K)), np.full((1, K), np.nan), [0.1, 0, 0, 0.2, 0.6, 0.1, 0]])
    assert dominant(e).tolist() == ["sad", "unknown", "unknown", "neutral"]


def test_weights_must_sum_to_one():
    with pytest.raises(ConfigError, match="must sum to 1"):
        PriorityConfig(w_emotion=0.5)
    PriorityConfig(w_emotion=0.45 + 5e-7)  # within tolerance


@pytest.mark.parametrize("name,value", [("w_stale", -0.1), ("stale_scale_s", 0.0), ("damage_scale_cells", -1.0),
                                        ("immobile_after_s", float("inf")), ("alert_threshold", 1.5),
                                        ("emotion_smoothing", 0.0), ("emotion_smoothing", 1.1),
                                        ("immobile_radius_cells", "1")])
def test_priority_config_rejects_bad_values_naming_the_field(name, value):
    with pytest.raises(ConfigError, match=f"^{name}: "):
        PriorityConfig(**{name: value})


# --- what a database hands over: NULLs, small integer cells, rounding (found by mutation testing) ----

def test_a_database_null_is_unknown_in_every_input():
    """SQL NULL arrives as None: it counts as 'not known' (no stay, just seen, no damage, no alert),
    never as a TypeError from an object array."""
    assert immobile([0, None, 0, 0], [100, 100, None, 100], [0.5, 0.5, 0.5, None], CFG).tolist() == \
        [True, False, False, False]
    neutral = onehot("neutral", "neutral")
    p = priority(neutral, [None, 0.0], [None, False], [None, np.inf], CFG)
    assert p.tolist() == pytest.approx([CFG.w_emotion * DISTRESS["neutral"]] * 2)
    assert alerts_due([0.7, None, 0.2], CFG).tolist() == [True, False, False]


def test_nan_since_last_seen_counts_as_just_seen():
    just_seen = score(since=0.0)[0]
    assert score(since=np.nan)[0] == just_seen and score(since=-5.0)[0] == just_seen < score(since=60.0)[0]


def test_distances_of_small_unsigned_cells_do_not_wrap_around():
    """Grid cells often travel as uint8 / uint16: 0 - 3 must be -3, not 253."""
    pos = np.array([[0, 0], [10, 10]], dtype=np.uint8)
    severe = np.array([[3, 4]], dtype=np.uint8)
    assert nearest_severe(pos, severe).tolist() == pytest.approx([5.0, np.hypot(7, 6)])


def test_weights_at_the_edge_of_their_tolerance_still_give_at_most_1():
    edge = PriorityConfig(w_emotion=0.45 + 9e-7)  # accepted: the weights sum to 1 within 1e-6
    p = score(onehot("fear"), since=1e15, imm=True, dist=0.0, cfg=edge)[0]
    assert p == 1.0


def test_one_malformed_row_leaves_the_others_known():
    rows = np.vstack([onehot("fear"), -onehot("sad")])  # a negative score: that row, and only it, is unknown
    assert distress(rows).tolist() == pytest.approx([1.0, DISTRESS["neutral"]])
    assert dominant(rows).tolist() == ["fear", "unknown"]


def test_smoothing_integer_scores_and_no_rows():
    fear, sad = onehot("fear").astype(int), onehot("sad").astype(int)  # integer one-hots blend, not truncate
    assert smooth_emotion(fear, sad, CFG)[0, EMOTIONS.index("fear")] == pytest.approx(1 - CFG.emotion_smoothing)
    assert smooth_emotion(None, np.zeros((0, K)), CFG).shape == (0, K)


# ---------------------------------------------------------------- the terms the API explains a priority with

def test_terms_are_the_documented_weights_times_each_sign_rounded_to_4_decimals():
    """README: distress 0.45, time unseen 0.2 (scale 300 s), immobile 0.2, near severe damage 0.15 (5 cells)."""
    fear = onehot("fear")[0]
    t = terms(fear, 300.0, True, 5.0, CFG)
    assert t == {"distress": round(0.45 * float(distress(onehot("fear"))[0]), 4),
                 "unseen": round(0.2 * (1 - np.exp(-1.0)), 4), "immobile": 0.2,
                 "near_severe": round(0.15 * np.exp(-1.0), 4)}
    assert all(v == round(v, 4) for v in t.values())


@pytest.mark.parametrize("emotion, since, imm, dist", [
    (None, 0.0, False, np.inf),  # unknown emotion, just seen, mobile, no damage known
    ("happy", 45.0, False, 12.0),
    ("sad", 1e6, True, 0.0),
    ("angry", float("nan"), False, float("nan")),  # database NULLs: just seen, no damage known
    ("neutral", -30.0, True, -2.0),  # a clock skew and a bad distance: clipped like priority's
])
def test_the_terms_add_up_to_the_priority(emotion, since, imm, dist):
    e = None if emotion is None else onehot(emotion)[0]
    t = terms(e, since, imm, dist, CFG)
    row = np.full((1, K), np.nan) if e is None else e[None]
    expected = priority(row, np.array([since]), np.array([imm]), np.array([dist]), CFG)[0]
    assert sum(t.values()) == pytest.approx(expected, abs=2e-4)  # four roundings to 4 decimals
    assert t["immobile"] == (0.2 if imm else 0.0)
    assert (t["near_severe"] == 0.0) == (not np.isfinite(dist) or dist > 1e3)


def test_terms_follow_the_config_they_are_given_each_rounded_to_4_decimals():
    cfg = PriorityConfig(w_emotion=0.123456, w_stale=0.3, w_immobile=0.376544, w_damage=0.2, stale_scale_s=10.0,
                         damage_scale_cells=2.0)
    mixed = 0.3 * onehot("fear")[0] + 0.7 * onehot("happy")[0]
    t = terms(mixed, 10.0, True, 2.0, cfg)
    assert t == {"distress": round(0.123456 * float(distress(mixed[None])[0]), 4),
                 "unseen": round(0.3 * (1 - np.exp(-1.0)), 4), "immobile": 0.3765,
                 "near_severe": round(0.2 * np.exp(-1.0), 4)}
