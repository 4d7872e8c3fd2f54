"""The sequential part of :func:`services.db.identify.match`, compiled with numba.

Each sighting depends on the survivors created, moved and given a face by the earlier ones, so the rules
run one row at a time. In plain numpy that costs a dozen small array calls per row, which dominated
ingestion; here the same loop runs compiled. The caller prepares everything that vectorises (the x-sorted
position columns, the candidates among the far survivors from blocks of matrix products, the track keys as
small integers) and turns the outputs back into the public types.

Every encoding distance a rule compares is computed here in float64 from the float32 encodings, like the
straightforward reference in the tests; the matrix products only preselect far candidates with a margin.

Compiled on first use and cached on disk (``cache=True``); arrays must come with the dtypes and C layout the
caller gives them, so that one compiled specialisation serves every call.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

NEW, TRACK, FACE, POSITION = 0, 1, 2, 3  # codes of ``how``; HOW[code] is the public string
HOW = np.array(["new", "track", "face", "position"], dtype=object)


@njit(cache=True, inline="always", fastmath={"reassoc"})  # reassociation lets the sum vectorise
def _d2(enc_k, enc_b, s0, col, q):
    """Squared distance between column ``col``'s encoding (old survivor row, or batch row + s0) and ``q``."""
    v = enc_k[col] if col < s0 else enc_b[col - s0]
    acc = 0.0
    for j in range(q.shape[0]):
        d = np.float64(v[j]) - np.float64(q[j])
        acc += d * d
    return acc


@njit(cache=True, inline="always")
def _plausible(col_pos, c, x, y, t, seen, walk, slack_m, cell_m):
    """Could a survivor at column ``c``'s position, last seen at ``seen``, have walked to (x, y) by ``t``?"""
    dx, dy = col_pos[c, 0] - x, col_pos[c, 1] - y
    return math.sqrt(dx * dx + dy * dy) * cell_m <= walk * abs(t - seen) + slack_m


@njit(cache=True)
def resolve(enc_k, enc_b, has_b, col_pos, by_x, xs, ys, times, track_of, tr_row, tr_time,
            far_ptr, far_idx, far_if_adopted, last_seen, last_reacq, pos_src, enc_src, pos_owner, is_far,
            max_d2, po, walk, slack_m, cell_m, ttl, reacq_s, strip_w,
            row, is_new, reacq, distance, how):
    """Apply the module rules to every batch row in order, updating the survivor state arrays in place.

    Columns ``0..S0-1`` are the old survivors' initial encodings/positions, ``S0 + i`` batch row ``i``'s.
    ``by_x`` orders the columns by x, and ``xs``/``ys`` are their coordinates in that order (the strips).
    ``pos_src``/``enc_src`` map a survivor to the column holding its current position/encoding (-1: no
    encoding), ``pos_owner`` a column to the survivor whose position it is (-1: none). ``track_of[i]`` is the
    batch row's index into ``tr_row``/``tr_time`` (-1: no track), whose ``tr_row`` is -1 until known. Far
    survivors (``is_far``) are not looked for in the strip: row ``i``'s candidates among them are
    ``far_idx[far_ptr[i]:far_ptr[i + 1]]``, plus those that adopted a face during the batch, checked one by
    one. Returns the number of survivors afterwards.
    """
    s0, b = enc_k.shape[0], enc_b.shape[0]
    n = s0
    adopted = np.empty(s0, np.int64)  # far survivors that adopted a face in this batch (rare)
    n_adopted = 0
    for i in range(b):
        t, has = times[i], has_b[i]
        x, y = col_pos[s0 + i, 0], col_pos[s0 + i, 1]
        q = enc_b[i]
        s, kind, dist = -1, NEW, math.nan
        k = track_of[i]
        if k >= 0 and tr_row[k] >= 0 and abs(t - tr_time[k]) <= ttl:
            r = tr_row[k]
            if has and enc_src[r] >= 0:
                dv = _d2(enc_k, enc_b, s0, enc_src[r], q)
                if dv <= max_d2:
                    s, kind, dist = r, TRACK, math.sqrt(dv)
            else:
                s, kind = r, TRACK
        if s < 0 and has:
            # nearest face, in the order strip (by x), far, far adopted; plausibility as in the module rules
            best = math.inf
            lo, hi = np.searchsorted(xs, x - strip_w, "left"), np.searchsorted(xs, x + strip_w, "right")
            for m in range(lo, hi):
                if abs(ys[m] - y) > strip_w:
                    continue
                c = by_x[m]
                r = pos_owner[c]
                if r < 0 or enc_src[r] < 0 or is_far[r]:
                    continue
                if _plausible(col_pos, c, x, y, t, last_seen[r], walk, slack_m, cell_m):  # cheaper: first
                    dv = _d2(enc_k, enc_b, s0, enc_src[r], q)
                    if dv < max_d2 and dv < best:
                        s, best = r, dv
            for m in range(far_ptr[i], far_ptr[i + 1] + n_adopted):
                r = far_idx[m] if m < far_ptr[i + 1] else adopted[m - far_ptr[i + 1]]
                if _plausible(col_pos, pos_src[r], x, y, t, last_seen[r], walk, slack_m, cell_m):
                    dv = _d2(enc_k, enc_b, s0, enc_src[r], q)
                    if dv < max_d2 and dv < best:
                        s, best = r, dv
            if s >= 0:
                kind, dist = FACE, math.sqrt(best)
        if s < 0:
            # nearest survivor within po, never two faces (they disagreed above)
            best = math.inf
            lo, hi = np.searchsorted(xs, x - po, "left"), np.searchsorted(xs, x + po, "right")
            for m in range(lo, hi):
                if abs(ys[m] - y) > po:
                    continue
                c = by_x[m]
                r = pos_owner[c]
                if r < 0 or (has and enc_src[r] >= 0):
                    continue
                dx, dy = col_pos[c, 0] - x, col_pos[c, 1] - y
                dc = math.sqrt(dx * dx + dy * dy)
                if dc <= po and dc < best and dc * cell_m <= walk * abs(t - last_seen[r]) + slack_m:
                    s, best = r, dc
            if s >= 0:
                kind = POSITION
        col = s0 + i
        if s < 0:
            s, n = n, n + 1
            last_seen[s] = last_reacq[s] = t
            pos_src[s], pos_owner[col] = col, s
            is_new[i] = reacq[i] = True
            if has:
                enc_src[s] = col
        else:
            if has and enc_src[s] < 0:  # a faceless survivor adopts the first face that reaches it
                enc_src[s] = col
                if s < s0 and far_if_adopted[s]:
                    is_far[s] = True
                    adopted[n_adopted] = s
                    n_adopted += 1
            if t > last_seen[s]:
                last_seen[s] = t
            if t - last_reacq[s] >= reacq_s:
                reacq[i] = True
                last_reacq[s] = t
                pos_owner[pos_src[s]] = -1
                pos_src[s], pos_owner[col] = col, s
        if k >= 0:
            tr_row[k], tr_time[k] = s, t
        row[i], distance[i], how[i] = s, dist, kind
    return n
