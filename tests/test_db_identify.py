"""Identification of survivor sightings: faces, tracks, positions, reacquaintance, and a slow reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.codec import FACE_ENCODING_DIM
from services.common.config import ConfigError
from services.db.identify import Batch, Known, MatchConfig, match

CFG = MatchConfig()
NAN_ENC = np.full(FACE_ENCODING_DIM, np.nan, np.float32)
_SHARED = np.random.default_rng(99).normal(size=FACE_ENCODING_DIM)
_SHARED *= 0.75 / np.linalg.norm(_SHARED)


def faces(rng: np.random.Generator, n: int) -> np.ndarray:
    """Encodings scaled like dlib's: norms ~1, different people ~0.8-1.2 apart."""
    u = rng.normal(size=(n, FACE_ENCODING_DIM))
    u *= 0.65 / np.linalg.norm(u, axis=1, keepdims=True)
    return (u + _SHARED).astype(np.float32)


def noisy(e: np.ndarray, rng: np.random.Generator, sigma: float = 0.3) -> np.ndarray:
    """The same person again: ~sigma away."""
    return (e + rng.normal(size=e.shape) * sigma / math.sqrt(FACE_ENCODING_DIM)).astype(np.float32)


def batch(rows: list[tuple]) -> Batch:
    """rows of (x, y, t, encoding or None, uav_id, track_id)."""
    return Batch(pos=[(r[0], r[1]) for r in rows], time_s=[r[2] for r in rows],
                 encoding=[NAN_ENC if r[3] is None else r[3] for r in rows],
                 uav_id=[r[4] for r in rows], track_id=[r[5] for r in rows])


def one(known: Known, x: float, y: float, t: float, enc=None, uav: int = 0, track: int = 0):
    m = match(known, batch([(x, y, t, enc, uav, track)]), CFG)
    return int(m.row[0]), str(m.how[0]), m


def test_the_encoding_generator_looks_like_dlib():
    rng = np.random.default_rng(0)
    e = faces(rng, 50)
    d = np.linalg.norm(e[:, None] - e[None], axis=2)[np.triu_indices(50, 1)]
    assert d.min() > 0.75 and d.max() < 1.25
    assert np.allclose(np.linalg.norm(e, axis=1), 1.0, atol=0.15)
    same = np.linalg.norm(noisy(e, rng) - e, axis=1)
    assert np.all((same > 0.2) & (same < 0.4))


def test_same_face_far_in_time_and_plausible_is_the_same_survivor():
    rng = np.random.default_rng(1)
    a = faces(rng, 1)[0]
    known = Known.empty()
    r0, how0, _ = one(known, 10, 10, 0.0, a)
    r1, how1, m = one(known, 30, 10, 300.0, noisy(a, rng))  # 200 m in 300 s: walkable
    assert (how0, how1) == ("new", "face") and r0 == r1 == 0 and len(known) == 1
    assert 0.2 < m.distance[0] < 0.4
    assert known.last_seen[0] == 300.0


def test_same_face_but_an_implausible_jump_is_a_new_survivor():
    rng = np.random.default_rng(2)
    a = faces(rng, 1)[0]
    known = Known.empty()
    one(known, 0, 0, 0.0, a)
    r, how, _ = one(known, 100, 0, 1.0, noisy(a, rng))  # 1 km in 1 s
    assert (r, how) == (1, "new") and len(known) == 2


def test_different_faces_in_one_place_are_different_survivors():
    rng = np.random.default_rng(3)
    e = faces(rng, 20)
    known = Known.empty()
    m = match(known, batch([(5, 5, float(i), e[i], 0, 0) for i in range(20)]), CFG)
    assert list(m.row) == list(range(20)) and m.new.all() and len(known) == 20
    assert np.array_equal(known.encoding, e)


def test_a_track_keeps_naming_its_survivor_until_its_ttl():
    rng = np.random.default_rng(4)
    known = Known.empty()
    one(known, 0, 0, 0.0, faces(rng, 1)[0], uav=1, track=7)
    r, how, _ = one(known, 5, 0, 5.0, None, uav=1, track=7)  # 5 cells off: too far for position alone
    assert (r, how) == (0, "track")
    assert one(known, 0, 0, 6.0, None, uav=2, track=7)[1] == "position"  # another UAV's track 7 is not ours
    r, how, _ = one(known, 10, 0, 40.0, None, uav=1, track=7)  # 35 s after the track's last sighting
    assert (r, how) == (1, "new")


def test_a_track_whose_face_disagrees_is_not_merged():
    rng = np.random.default_rng(5)
    a, b = faces(rng, 2)
    known = Known.empty()
    one(known, 0, 0, 0.0, a, uav=1, track=7)
    r, how, m = one(known, 0, 0, 1.0, noisy(a, rng), uav=1, track=7)
    assert (r, how) == (0, "track") and m.distance[0] < 0.6
    r, how, _ = one(known, 0, 0, 2.0, b, uav=1, track=7)  # ID switch: same place, other person
    assert (r, how) == (1, "new")
    assert known.tracks[(1, 7)][0] == 1  # the track now names the new person


def test_a_faceless_sighting_matches_by_position_only_close_by():
    rng = np.random.default_rng(6)
    known = Known.empty()
    one(known, 0, 0, 0.0, faces(rng, 1)[0])
    r, how, m = one(known, 1.5, 0, 600.0, None)
    assert (r, how) == (0, "position") and np.isnan(m.distance[0])
    r, how, _ = one(known, 4.0, 0, 1200.0, None)  # 2.5 cells from its last position: walkable, but too far
    assert (r, how) == (1, "new")


def test_the_nearest_faceless_candidate_wins():
    known = Known.empty()
    match(known, batch([(0, 0, 0.0, None, 0, 0), (3, 0, 0.0, None, 0, 0)]), CFG)
    assert one(known, 1.8, 0, 100.0, None)[:2] == (1, "position")


def test_a_face_near_a_survivor_with_another_face_is_a_new_survivor():
    rng = np.random.default_rng(7)
    a, b = faces(rng, 2)
    known = Known.empty()
    one(known, 0, 0, 0.0, a)
    assert one(known, 0.2, 0, 1.0, b)[:2] == (1, "new")


def test_a_faceless_survivor_adopts_the_first_face_that_reaches_it():
    rng = np.random.default_rng(8)
    a = faces(rng, 1)[0]
    known = Known.empty()
    one(known, 0, 0, 0.0, None)
    assert np.isnan(known.encoding[0]).all()
    assert one(known, 0.5, 0, 1.0, a)[:2] == (0, "position")
    np.testing.assert_array_equal(known.encoding[0], a)
    assert one(known, 20, 0, 200.0, noisy(a, rng))[:2] == (0, "face")


def test_position_and_emotion_move_only_at_reacquaintance():
    known = Known.empty()
    _, _, m = one(known, 0, 0, 0.0, None)
    assert m.reacquainted[0] and m.new[0]
    _, _, m = one(known, 0.5, 0, 5.0, None)
    assert not m.reacquainted[0] and known.pos[0].tolist() == [0, 0] and known.last_seen[0] == 5.0
    _, _, m = one(known, 1.0, 0, 10.0, None)
    assert m.reacquainted[0] and known.pos[0].tolist() == [1.0, 0] and known.last_reacq[0] == 10.0
    _, _, m = one(known, 1.5, 0, 15.0, None)  # 5 s after the last reacquaintance, not after the first sighting
    assert not m.reacquainted[0] and known.pos[0].tolist() == [1.0, 0]


def test_one_new_person_seen_twice_in_a_batch_is_one_survivor():
    rng = np.random.default_rng(9)
    a = faces(rng, 1)[0]
    known = Known.empty()
    m = match(known, batch([(0, 0, 0.0, a, 0, 0), (4, 0, 30.0, noisy(a, rng), 1, 0),
                            (4.5, 0, 31.0, None, 2, 0)]), CFG)
    assert m.row.tolist() == [0, 0, 0] and m.new.tolist() == [True, False, False]
    assert m.how.tolist() == ["new", "face", "position"] and len(known) == 1
    assert m.reacquainted.tolist() == [True, True, False] and known.pos[0].tolist() == [4, 0]


def test_new_ids_fill_the_new_rows_or_leave_placeholders():
    known = Known.empty()
    match(known, batch([(0, 0, 0.0, None, 0, 0), (50, 0, 0.0, None, 0, 0)]), CFG)
    assert known.ids.tolist() == [-1, -1]
    known.ids[:] = [11, 12]
    m = match(known, batch([(0, 0, 1.0, None, 0, 0), (90, 0, 1.0, None, 0, 0)]), CFG,
              new_ids=lambda n: np.arange(100, 100 + n))
    assert m.row.tolist() == [0, 2] and known.ids.tolist() == [11, 12, 100]
    with pytest.raises(ValueError, match="new_ids"):
        match(known, batch([(200, 0, 2.0, None, 0, 0)]), CFG, new_ids=lambda n: np.arange(n + 1))


def test_expired_tracks_are_pruned():
    known = Known.empty()
    match(known, batch([(0, 0, 0.0, None, 1, 1), (9, 9, 100.0, None, 1, 2)]), CFG)
    assert list(known.tracks) == [(1, 2)]


# ---- the vectorised match against a straightforward per-sighting loop ----

def reference(known: Known, b: Batch, cfg: MatchConfig):
    pos = [p.copy() for p in known.pos]
    seen, reacq = list(known.last_seen), list(known.last_reacq)
    enc = [None if np.isnan(e).any() else e.astype(np.float64) for e in known.encoding]
    tracks = dict(known.tracks)
    rows, hows, news, reacqs, dists = [], [], [], [], []

    def plausible(r, p, t):
        walk = cfg.walk_speed_mps * abs(t - seen[r]) + cfg.slack_cells * cfg.cell_m
        return np.hypot(*(pos[r] - p)) * cfg.cell_m <= walk

    for i in range(len(b)):
        p, t = b.pos[i], b.time_s[i]
        e = None if np.isnan(b.encoding[i]).any() else b.encoding[i].astype(np.float64)
        key = (int(b.uav_id[i]), int(b.track_id[i]))
        s, how, dist = -1, "new", math.nan
        if key[1] and key in tracks and abs(t - tracks[key][1]) <= cfg.track_ttl_s:
            r = tracks[key][0]
            if e is None or enc[r] is None:
                s, how = r, "track"
            elif np.linalg.norm(e - enc[r]) <= cfg.max_distance:
                s, how, dist = r, "track", np.linalg.norm(e - enc[r])
        if s < 0 and e is not None:
            best = math.inf
            for r in range(len(pos)):
                if enc[r] is not None:
                    d = np.linalg.norm(e - enc[r])
                    if d < cfg.max_distance and plausible(r, p, t) and d < best:
                        s, how, dist, best = r, "face", d, d
        if s < 0:
            best = math.inf
            for r in range(len(pos)):
                if e is not None and enc[r] is not None:
                    continue
                d = np.hypot(*(pos[r] - p))
                if d <= cfg.position_only_cells and plausible(r, p, t) and d < best:
                    s, how, best = r, "position", d
        if s < 0:
            s = len(pos)
            pos.append(p.copy())
            seen.append(t)
            reacq.append(t)
            enc.append(e)
            news.append(True)
            reacqs.append(True)
        else:
            news.append(False)
            if enc[s] is None:
                enc[s] = e
            seen[s] = max(seen[s], t)
            reacqs.append(t - reacq[s] >= cfg.reacquaintance_s)
            if reacqs[-1]:
                pos[s], reacq[s] = p.copy(), t
        if key[1]:
            tracks[key] = (s, t)
        rows.append(s)
        hows.append(how)
        dists.append(dist)
    return rows, hows, news, reacqs, dists, np.array(pos), np.array(seen), np.array(reacq), enc


@pytest.mark.parametrize("seed, span_s, since_s, size", [
    (42, 60.0, 100.0, 40.0),   # a long batch: a wide search strip, the oldest survivors searched exhaustively
    (7, 2.0, 300.0, 40.0),     # a short batch: the narrow strip, many far survivors
    (11, 1.0, 5.0, 15.0),      # everyone recent and crowded: the strip does all the work
])
def test_the_vectorised_match_equals_a_slow_reference(seed, span_s, since_s, size):
    rng = np.random.default_rng(seed)
    S, B = 200, 300
    people = faces(rng, S + 60)  # 200 known, 60 newcomers
    k_enc = people[:S].copy()
    k_enc[rng.random(S) < 0.3] = np.nan
    known = Known(ids=np.arange(S), pos=rng.uniform(0, size, (S, 2)), last_seen=rng.uniform(-since_s, 0, S),
                  last_reacq=np.zeros(S), encoding=k_enc,
                  tracks={(u, tr): (int(rng.integers(S)), -5.0) for u in range(3) for tr in range(1, 4)})
    known.last_reacq = known.last_seen - rng.uniform(0, 20, S)
    who = rng.integers(0, S + 60, B)
    pos = np.where(who[:, None] < S, known.pos[np.minimum(who, S - 1)], rng.uniform(0, size, (B, 2)))
    pos = pos + rng.normal(0, 1.0, (B, 2))
    enc = noisy(people[who], rng)
    enc[rng.random(B) < 0.4] = np.nan
    b = Batch(pos=pos, time_s=np.sort(rng.uniform(0, span_s, B)), encoding=enc,
              uav_id=rng.integers(0, 3, B), track_id=rng.integers(0, 4, B))
    ref_known = Known(known.ids.copy(), known.pos.copy(), known.last_seen.copy(), known.last_reacq.copy(),
                      known.encoding.copy(), dict(known.tracks))
    rows, hows, news, reacqs, dists, rpos, rseen, rreacq, renc = reference(ref_known, b, CFG)
    m = match(known, b, CFG)
    assert m.row.tolist() == rows
    assert m.how.tolist() == hows
    assert m.new.tolist() == news and m.reacquainted.tolist() == reacqs
    np.testing.assert_allclose(m.distance, np.array(dists, np.float32), atol=1e-4)
    assert all(hows.count(h) >= 5 for h in ("new", "track", "face", "position")), hows
    np.testing.assert_array_equal(known.pos, rpos)
    np.testing.assert_array_equal(known.last_seen, rseen)
    np.testing.assert_array_equal(known.last_reacq, rreacq)
    np.testing.assert_array_equal(known.encoding, np.array([NAN_ENC if e is None else e for e in renc], np.float32))
    assert len(known.ids) == len(rpos) and (known.ids[S:] == -1).all()


@pytest.mark.parametrize("name,value", [("max_distance", 0.0), ("cell_m", -1.0), ("walk_speed_mps", -0.1),
                                        ("slack_cells", float("nan")), ("track_ttl_s", "30"),
                                        ("reacquaintance_s", -1.0), ("position_only_cells", True)])
def test_match_config_rejects_bad_values_naming_the_field(name, value):
    with pytest.raises(ConfigError, match=f"^{name}: "):
        MatchConfig(**{name: value})


def test_a_batch_with_ragged_fields_is_rejected():
    with pytest.raises(ValueError, match="same number of rows"):
        Batch(pos=np.zeros((2, 2)), time_s=np.zeros(3), encoding=np.zeros((2, FACE_ENCODING_DIM)),
              uav_id=np.zeros(2), track_id=np.zeros(2))


def reference_by_rows(known: Known, b: Batch, cfg: MatchConfig):
    """The same rules as ``reference``, one sighting at a time but numpy across survivors: fast enough for
    thousands of sightings (distances in float64, ties to the lowest row)."""
    S, B, n = len(known), len(b), len(known)
    pos, seen, reacq = np.zeros((S + B, 2)), np.zeros(S + B), np.zeros(S + B)
    pos[:S], seen[:S], reacq[:S] = known.pos, known.last_seen, known.last_reacq
    enc = np.full((S + B, FACE_ENCODING_DIM), np.nan)
    enc[:S] = known.encoding
    has = ~np.isnan(enc).any(axis=1)
    tracks = dict(known.tracks)
    rows, hows, news, reacqs, dists = [], [], [], [], []
    for i in range(B):
        p, t, e = b.pos[i], b.time_s[i], b.encoding[i].astype(np.float64)
        e_has = not np.isnan(e).any()
        key = (int(b.uav_id[i]), int(b.track_id[i]))
        s, how, dist = -1, "new", math.nan
        if key[1] and key in tracks and abs(t - tracks[key][1]) <= cfg.track_ttl_s:
            r = tracks[key][0]
            d = np.linalg.norm(e - enc[r])
            if not (e_has and has[r]):
                s, how = r, "track"
            elif d <= cfg.max_distance:
                s, how, dist = r, "track", d
        dc = np.hypot(pos[:n, 0] - p[0], pos[:n, 1] - p[1])
        plausible = dc * cfg.cell_m <= cfg.walk_speed_mps * np.abs(t - seen[:n]) + cfg.slack_cells * cfg.cell_m
        if s < 0 and e_has:
            d = np.linalg.norm(enc[:n] - e, axis=1)
            ok = has[:n] & (d < cfg.max_distance) & plausible
            if ok.any():
                s = int(np.argmin(np.where(ok, d, np.inf)))
                how, dist = "face", d[s]
        if s < 0:
            ok = (dc <= cfg.position_only_cells) & plausible & ~(has[:n] & e_has)
            if ok.any():
                s, how = int(np.argmin(np.where(ok, dc, np.inf))), "position"
        if s < 0:
            s, n = n, n + 1
            pos[s], seen[s], reacq[s], enc[s], has[s] = p, t, t, e, e_has
            news.append(True)
            reacqs.append(True)
        else:
            news.append(False)
            if not has[s] and e_has:
                enc[s], has[s] = e, True
            seen[s] = max(seen[s], t)
            reacqs.append(t - reacq[s] >= cfg.reacquaintance_s)
            if reacqs[-1]:
                pos[s], reacq[s] = p, t
        if key[1]:
            tracks[key] = (s, t)
        rows.append(s)
        hows.append(how)
        dists.append(dist)
    return rows, hows, news, reacqs, dists, pos[:n], seen[:n], reacq[:n], enc[:n].astype(np.float32), tracks


@pytest.mark.parametrize("seed, span_s", [(3, 3.0), (5, 40.0)])
def test_a_large_batch_equals_the_row_by_row_reference(seed, span_s):
    """2,000 known (some seen long ago: the far path; some faceless: adoption), 3,000 sightings with tracks."""
    rng = np.random.default_rng(seed)
    S, B, size = 2000, 3000, 60.0
    people = faces(rng, S + 300)
    k_enc = people[:S].copy()
    k_enc[rng.random(S) < 0.3] = np.nan
    seen = np.where(rng.random(S) < 0.5, rng.uniform(-5, 0, S), rng.uniform(-600, -20, S))
    known = Known(ids=np.arange(S), pos=rng.uniform(0, size, (S, 2)), last_seen=seen,
                  last_reacq=seen - rng.uniform(0, 20, S), encoding=k_enc,
                  tracks={(u, tr): (int(rng.integers(S)), -5.0) for u in range(5) for tr in range(1, 6)})
    who = rng.integers(0, S + 300, B)
    pos = np.where(who[:, None] < S, known.pos[np.minimum(who, S - 1)], rng.uniform(0, size, (B, 2)))
    pos = pos + rng.normal(0, 0.7, (B, 2))
    enc = noisy(people[who], rng)
    enc[rng.random(B) < 0.3] = np.nan
    b = Batch(pos=pos, time_s=np.sort(rng.uniform(0, span_s, B)), encoding=enc,
              uav_id=rng.integers(0, 5, B), track_id=rng.integers(0, 6, B))
    ref_known = Known(known.ids.copy(), known.pos.copy(), known.last_seen.copy(), known.last_reacq.copy(),
                      known.encoding.copy(), dict(known.tracks))
    rows, hows, news, reacqs, dists, rpos, rseen, rreacq, renc, rtracks = reference_by_rows(ref_known, b, CFG)
    m = match(known, b, CFG)
    assert all(hows.count(h) >= 50 for h in ("new", "track", "face", "position")), hows
    assert m.row.tolist() == rows
    assert m.how.tolist() == hows
    assert m.new.tolist() == news and m.reacquainted.tolist() == reacqs
    np.testing.assert_allclose(m.distance, np.array(dists, np.float32), atol=1e-5)
    np.testing.assert_array_equal(known.pos, rpos)
    np.testing.assert_array_equal(known.last_seen, rseen)
    np.testing.assert_array_equal(known.last_reacq, rreacq)
    np.testing.assert_array_equal(known.encoding, renc)
    cutoff = b.time_s.max() - CFG.track_ttl_s
    assert known.tracks == {k: v for k, v in rtracks.items() if v[1] >= cutoff}
