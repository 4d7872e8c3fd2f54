"""Identification, pinned by the mutation run (issue 17): the documented numbers, the far search, the
types handed back, and the edges of the batch preparation in :func:`services.db.identify.match`.

The thresholds are the README's (face distance 0.6, walk 1.5 m/s, position radius 2 cells,
reacquaintance 10 s) and the config's documented defaults (10 m cells, 1.5 cells of ground-projection
slack, tracks named for 30 s), written out here rather than read from ``MatchConfig``.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.common.codec import FACE_ENCODING_DIM
from services.db.identify import Batch, Known, MatchConfig, match

FACE_DISTANCE = 0.6  # README: encoding distance under 0.6
WALK_MPS = 1.5  # README: where the move is walkable (1.5 m/s)
RADIUS_CELLS = 2.0  # README: else (no face) by position within 2 cells
REACQ_S = 10.0  # README: 10 s where no scenario is given
CELL_M = 10.0  # README: a cube is cell_m = 10 m
SLACK_CELLS = 1.5  # the config's documented ground-projection error of one sighting
TRACK_TTL_S = 30.0  # the config's documented track lifetime

CFG = MatchConfig()
NAN_ENC = np.full(FACE_ENCODING_DIM, np.nan, np.float32)


def unit(i: int) -> np.ndarray:
    e = np.zeros(FACE_ENCODING_DIM)
    e[i] = 1.0
    return e


def face(seed: int, norm: float = 1.0) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=FACE_ENCODING_DIM)
    return (v * norm / np.linalg.norm(v)).astype(np.float32)


def away(e: np.ndarray, d: float, axis: int = 0) -> np.ndarray:
    """``e`` moved ``d`` along one axis: exactly ``d`` away to float32 precision."""
    return (e.astype(np.float64) + d * unit(axis)).astype(np.float32)


def batch(rows: list[tuple]) -> Batch:
    """rows of (x, y, t, encoding or None[, uav_id, track_id])."""
    rows = [r + (0, 0) if len(r) == 4 else r for r in rows]
    return Batch(pos=[(r[0], r[1]) for r in rows], time_s=[r[2] for r in rows],
                 encoding=[NAN_ENC if r[3] is None else r[3] for r in rows],
                 uav_id=[r[4] for r in rows], track_id=[r[5] for r in rows])


def known_of(rows: list[tuple], tracks: dict | None = None) -> Known:
    """rows of (x, y, last_seen, encoding or None): survivors as a database would hand them over."""
    return Known(ids=np.arange(1, len(rows) + 1), pos=np.array([(r[0], r[1]) for r in rows], np.float64),
                 last_seen=np.array([r[2] for r in rows], np.float64),
                 last_reacq=np.array([r[2] for r in rows], np.float64),
                 encoding=np.array([NAN_ENC if r[3] is None else r[3] for r in rows], np.float32),
                 tracks=dict(tracks or {}))


def hows(m) -> list[tuple[int, str]]:
    return list(zip(m.row.tolist(), m.how.tolist(), strict=True))


def test_the_documented_defaults():
    assert (CFG.max_distance, CFG.walk_speed_mps, CFG.position_only_cells, CFG.reacquaintance_s) == (
        FACE_DISTANCE, WALK_MPS, RADIUS_CELLS, REACQ_S)
    assert (CFG.cell_m, CFG.slack_cells, CFG.track_ttl_s) == (CELL_M, SLACK_CELLS, TRACK_TTL_S)


# ---- the face distance: under 0.6 is the same person, near survivors and far ones alike ----

@pytest.mark.parametrize("seen_s", [-1.0, -1000.0], ids=["recent", "seen-long-ago"])
@pytest.mark.parametrize("norm", [1.0, 1.5], ids=["dlib-norm", "large-norm"])
def test_a_face_just_under_the_distance_matches_and_just_over_does_not(seen_s, norm):
    a = face(1, norm)
    for d, expect in [(FACE_DISTANCE - 0.001, "face"), (FACE_DISTANCE + 0.001, "new")]:
        known = known_of([(0, 0, seen_s, a)])
        m = match(known, batch([(1, 0, 0.0, away(a, d))]), CFG)
        assert hows(m) == [(0 if expect == "face" else 1, expect)], (d, seen_s, norm)
        if expect == "face":
            assert m.distance[0] == pytest.approx(d, abs=1e-5)


@pytest.mark.parametrize("seen_s", [-1.0, -1000.0], ids=["recent", "seen-long-ago"])
def test_small_encodings_on_either_side_of_the_origin_match_by_their_distance(seen_s):
    """0.58 apart through the origin: whatever the encodings' norms or their angle."""
    a = (0.29 * unit(3)).astype(np.float32)
    known = known_of([(0, 0, seen_s, a)])
    m = match(known, batch([(1, 0, 0.0, (-a).astype(np.float32))]), CFG)
    assert hows(m) == [(0, "face")] and m.distance[0] == pytest.approx(0.58, abs=1e-6)


def test_far_survivors_are_found_in_every_block_of_a_long_batch():
    """300 sightings (two blocks of the far preselection): the first and the last name survivors last seen
    long ago by their faces, the faceless ones between are new people far away."""
    a, b, c = face(2), face(3), face(4)
    known = known_of([(0, 0, -1000.0, a), (0, 50, -1000.0, b)])
    rows = [(0, 50.5, 0.0, b)] + [(1000 + 10 * i, 0, 0.0, None) for i in range(297)]
    rows += [(0.5, 0, 0.0, a), (3000, 3000, 0.0, c)]
    m = match(known, batch(rows), CFG)
    assert hows(m)[0] == (1, "face") and hows(m)[298] == (0, "face")
    assert hows(m)[299] == (299, "new") and m.how[1:298].tolist() == ["new"] * 297
    assert len(known) == 300


# ---- walking: 1.5 m/s plus 1.5 cells of slack, whatever the time origin and its direction ----

@pytest.mark.parametrize("t0", [0.0, -100.0, -50.0, 1000.0])
def test_one_person_walking_the_whole_walkable_distance_within_a_batch(t0):
    """100 s: 150 m walked plus 15 m of slack = 16.5 cells exactly; 16.6 is too far for the same face."""
    a = face(5)
    for x, expect in [(16.5, [(0, "new"), (0, "face")]), (16.6, [(0, "new"), (1, "new")])]:
        known = Known.empty()
        m = match(known, batch([(0, 0, t0, a), (x, 0, t0 + 100.0, a)]), CFG)
        assert hows(m) == expect, (t0, x)


@pytest.mark.parametrize("t0", [0.0, -1000.0, 1000.0])
@pytest.mark.parametrize("ago", [36.0, -36.0], ids=["seen-before", "seen-after"])
def test_a_survivor_six_cells_away_is_found_after_36_seconds_either_way(t0, ago):
    """36 s: 54 m + 15 m of slack = 6.9 cells of reach, so 6 cells is walkable (judged by |dt|)."""
    a = face(6)
    known = known_of([(0, 0, t0 - ago, a)])
    m = match(known, batch([(6, 0, t0, a)]), CFG)
    assert hows(m) == [(0, "face")]
    known = known_of([(0, 0, t0 - ago, a)])
    assert hows(match(known, batch([(7, 0, t0, a)]), CFG)) == [(1, "new")]  # 70 m > 69 m


def test_a_faceless_sighting_joins_within_two_cells_only():
    for x, expect in [(RADIUS_CELLS, (0, "position")), (RADIUS_CELLS + 0.01, (1, "new"))]:
        known = known_of([(0, 0, 0.0, None)])
        assert hows(match(known, batch([(x, 0, 600.0, None)]), CFG)) == [expect]


def test_reacquaintance_after_ten_seconds():
    known = known_of([(0, 0, 0.0, None)])
    m = match(known, batch([(0.5, 0, REACQ_S - 0.01, None), (1.0, 0, REACQ_S, None)]), CFG)
    assert m.reacquainted.tolist() == [False, True] and known.pos[0].tolist() == [1.0, 0.0]
    assert known.last_reacq[0] == REACQ_S and known.last_seen[0] == REACQ_S


def test_equidistant_candidates_go_to_the_lower_row():
    """Two faceless survivors 1 cell either side of the sighting, among others on the same x: the lower row,
    as in the straightforward reference (the x-sorted strip keeps rows in order on equal x)."""
    rows = [(0, 100 + i, 0.0, None) for i in range(30)] + [(5, 100, 0.0, None)] * 3
    rows += [(0, 200 + i, 0.0, None) for i in range(30)]
    rows[35], rows[56] = (0, 1, 0.0, None), (0, -1, 0.0, None)
    known = known_of(rows)
    assert hows(match(known, batch([(0, 0, 1000.0, None)]), CFG)) == [(35, "position")]


# ---- tracks ----

def test_a_track_seen_exactly_its_ttl_ago_is_kept_and_still_names_its_survivor():
    known = Known.empty()
    match(known, batch([(0, 0, 0.0, None, 1, 7)]), CFG)
    match(known, batch([(500, 500, TRACK_TTL_S, None, 2, 1)]), CFG)  # the batch's latest time: ttl later
    assert known.tracks[(1, 7)] == (0, 0.0)
    m = match(known, batch([(20, 0, TRACK_TTL_S, None, 1, 7)]), CFG)
    assert hows(m) == [(0, "track")]
    match(known, batch([(900, 900, 2 * TRACK_TTL_S + 1, None, 0, 0)]), CFG)
    assert (1, 7) not in known.tracks and (2, 1) not in known.tracks


def test_rows_without_a_track_are_not_named_by_the_batch_s_tracks():
    known = Known.empty()
    m = match(known, batch([(0, 0, 0.0, None, 1, 1), (50, 0, 0.0, None, 1, 2), (100, 0, 0.0, None, 1, 0),
                            (150, 0, 0.0, None, 2, 0)]), CFG)
    assert hows(m) == [(0, "new"), (1, "new"), (2, "new"), (3, "new")]
    assert set(known.tracks) == {(1, 1), (1, 2)}


def test_track_times_handed_over_as_integers_are_kept_to_the_fraction():
    known = known_of([(0, 0, 0.0, None)], tracks={(1, 7): (0, 0)})
    m = match(known, batch([(5, 0, 2.5, None, 1, 7)]), CFG)
    assert hows(m) == [(0, "track")] and known.tracks[(1, 7)] == (0, 2.5)


# ---- what match hands back, and what it keeps ----

def test_the_results_have_the_documented_types():
    a = face(7)
    known = known_of([(0, 0, 0.0, a)])
    m = match(known, batch([(0.5, 0, 1.0, away(a, 0.3)), (90, 0, 1.0, None)]), CFG)
    assert m.row.dtype == np.int64 and m.new.dtype == bool and m.reacquainted.dtype == bool
    assert m.distance.dtype == np.float32 and m.how.dtype == object
    assert m.row.tolist() == [0, 1] and m.new.tolist() == [False, True] and m.how.tolist() == ["face", "new"]
    assert m.reacquainted.tolist() == [False, True]
    assert m.distance[0] == pytest.approx(0.3, abs=1e-5) and np.isnan(m.distance[1])


def test_the_empty_known_has_the_documented_shapes():
    k = Known.empty()
    assert len(k) == 0 and k.tracks == {} and k.enc_sq is None
    assert (k.ids.shape, k.ids.dtype) == ((0,), np.int64)
    assert (k.pos.shape, k.pos.dtype) == ((0, 2), np.float64)
    assert (k.last_seen.shape, k.last_seen.dtype) == ((0,), np.float64)
    assert (k.last_reacq.shape, k.last_reacq.dtype) == ((0,), np.float64)
    assert (k.encoding.shape, k.encoding.dtype) == ((0, FACE_ENCODING_DIM), np.float32)


def test_survivors_handed_over_loosely_typed_come_back_typed():
    """float64 encodings, integer positions and times, float ids (as a database might hand them over)."""
    a = face(8)
    known = Known(ids=np.array([7.0]), pos=np.array([[0, 0]]), last_seen=np.array([0]),
                  last_reacq=np.array([0]), encoding=a[None].astype(np.float64))
    m = match(known, batch([(0.5, 0, 1.0, a), (50, 0, 1.0, face(9))]), CFG,
              new_ids=lambda n: np.arange(100, 100 + n, dtype=np.uint64))
    assert hows(m) == [(0, "face"), (1, "new")]
    assert known.ids.dtype == np.int64 and known.ids.tolist() == [7, 100]
    assert known.encoding.dtype == np.float32 and known.encoding.shape == (2, FACE_ENCODING_DIM)
    np.testing.assert_array_equal(known.encoding, np.stack([a, face(9)]))
    assert known.pos.dtype == np.float64 and known.pos.tolist() == [[0, 0], [50, 0]]
    assert known.last_seen.dtype == np.float64 and known.last_seen.tolist() == [1.0, 1.0]


def test_matching_into_the_empty_known_gives_typed_survivors():
    known = Known.empty()
    match(known, batch([(0, 0, 0.0, face(10)), (50, 0, 0.0, None)]), CFG)
    assert known.ids.dtype == np.int64 and known.ids.tolist() == [-1, -1]
    assert known.encoding.dtype == np.float32 and known.pos.dtype == np.float64
    assert known.pos.shape == (2, 2) and known.encoding.shape == (2, FACE_ENCODING_DIM)


def test_a_stale_cache_of_squared_norms_is_recomputed():
    """The caller appended a survivor after the last match: its face is still found."""
    a, b = face(11), face(12)
    known = Known.empty()
    match(known, batch([(0, 0, 0.0, a)]), CFG)
    assert known.enc_sq is not None and len(known.enc_sq) == 1
    known.ids = np.array([1, 2])
    known.pos = np.array([[0.0, 0.0], [40.0, 0.0]])
    known.last_seen, known.last_reacq = np.array([0.0, 0.0]), np.array([0.0, 0.0])
    known.encoding = np.stack([a, b])
    m = match(known, batch([(40.5, 0, 1.0, b), (0.5, 0, 1.0, a)]), CFG)
    assert hows(m) == [(1, "face"), (0, "face")] and len(known.enc_sq) == 2


def test_faces_learnt_in_one_batch_are_found_in_the_next():
    """New survivors' faces and an old faceless survivor's adopted face are kept for the next batch."""
    a, b, c = face(13), face(14), face(15)
    known = known_of([(0, 0, 0.0, None), (100, 0, 0.0, face(16))])
    m = match(known, batch([(0.5, 0, 1.0, a), (200, 0, 1.0, b), (300, 0, 1.0, c)]), CFG)
    assert hows(m) == [(0, "position"), (2, "new"), (3, "new")]
    m = match(known, batch([(305, 0, 60.0, c), (205, 0, 60.0, b), (5, 0, 60.0, a)]), CFG)
    assert hows(m) == [(3, "face"), (2, "face"), (0, "face")]


def test_an_empty_batch_changes_nothing():
    known = known_of([(0, 0, 0.0, face(17))], tracks={(1, 1): (0, -1000.0)})
    empty = Batch(pos=np.zeros((0, 2)), time_s=[], encoding=np.zeros((0, FACE_ENCODING_DIM)), uav_id=[], track_id=[])
    m = match(known, empty, CFG)
    assert len(m.row) == len(m.how) == 0 and len(known) == 1
    assert known.tracks == {(1, 1): (0, -1000.0)}


# ---- the batch ----

def test_a_batch_coerces_its_fields():
    b = Batch(pos=[0, 0, 1, 1], time_s=[[0], [1]], encoding=np.zeros(2 * FACE_ENCODING_DIM),
              uav_id=[[1.0], [2.0]], track_id=[[3.0], [0.0]])
    assert len(b) == 2
    assert (b.pos.shape, b.pos.dtype) == ((2, 2), np.float64) and b.pos.tolist() == [[0, 0], [1, 1]]
    assert (b.time_s.shape, b.time_s.dtype) == ((2,), np.float64)
    assert (b.encoding.shape, b.encoding.dtype) == ((2, FACE_ENCODING_DIM), np.float32)
    assert (b.uav_id.shape, b.uav_id.dtype) == ((2,), np.int64) and b.uav_id.tolist() == [1, 2]
    assert (b.track_id.shape, b.track_id.dtype) == ((2,), np.int64) and b.track_id.tolist() == [3, 0]


@pytest.mark.parametrize("field", ["pos", "time_s", "encoding", "uav_id", "track_id"])
def test_a_batch_with_one_field_of_another_length_is_refused(field):
    fields = {"pos": np.zeros((2, 2)), "time_s": np.zeros(2), "encoding": np.zeros((2, FACE_ENCODING_DIM)),
              "uav_id": np.zeros(2), "track_id": np.zeros(2)}
    fields[field] = np.concatenate([fields[field], fields[field][:1]])
    with pytest.raises(ValueError, match=r"^Batch: all fields must have the same number of rows$"):
        Batch(**fields)


def test_new_ids_handed_back_as_rows_of_one_column():
    """As a database's ``RETURNING id`` hands them back: one row per new survivor."""
    known = Known.empty()
    match(known, batch([(0, 0, 0.0, None), (50, 0, 0.0, None)]), CFG,
          new_ids=lambda n: [(100 + i,) for i in range(n)])
    assert known.ids.tolist() == [100, 101] and known.ids.dtype == np.int64
