"""Whether a cloth passes through itself: exact edge-triangle crossing tests (numba, float64).

The judge of the self-collision response, kept apart from it: a proximity response can miss a
layer pushed through within one substep (a too-fast handle), so `swatch generate` checks every
saved frame of a self-colliding scene with `first_crossing` and rejects the scene if one layer
passes through another: an edge of the triangulation through a triangle further than the
response's excluded 1-ring away in the rest mesh (`LAYERS`). A crease folded over its
neighbouring quad (a 1-ring pair, left to the bending springs) is counted with `ring = 0` but
not rejected. Orientation signs are exact enough in float64 for these sizes; a segment merely
touching a triangle (a zero volume) does not count.

`count_crossings` tests every (edge, triangle) pair (the reference, no broad phase to trust);
`count_crossings_hashed` buckets triangles by their boxes in a uniform grid as wide as the
longest edge, so a frame costs about one pass over the edges, and finds the same pairs.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from swatch.factory.cloth import triangles

_JIT = dict(cache=True, nogil=True, error_model="numpy")
#: the rest-mesh distance below which a crossing is a crease, not a layer: the response's
#: own exclusion (a vertex and the quads of its 1-ring)
LAYERS = 1


@nb.njit(**_JIT)
def _orient(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz):
    """Signed volume (b - a) x (c - a) . (d - a): which side of plane abc the point d is."""
    ux, uy, uz = bx - ax, by - ay, bz - az
    vx, vy, vz = cx - ax, cy - ay, cz - az
    wx, wy, wz = dx - ax, dy - ay, dz - az
    return (ux * (vy * wz - vz * wy) - uy * (vx * wz - vz * wx) + uz * (vx * wy - vy * wx))


@nb.njit(**_JIT)
def _segment_crosses(P, i, j, a, b, c):
    """Whether segment P[i]P[j] passes through the interior of triangle P[a]P[b]P[c]: its ends
    strictly on opposite sides of the plane, and the three edge volumes of one sign."""
    s1 = _orient(P[a, 0], P[a, 1], P[a, 2], P[b, 0], P[b, 1], P[b, 2], P[c, 0], P[c, 1],
                 P[c, 2], P[i, 0], P[i, 1], P[i, 2])
    s2 = _orient(P[a, 0], P[a, 1], P[a, 2], P[b, 0], P[b, 1], P[b, 2], P[c, 0], P[c, 1],
                 P[c, 2], P[j, 0], P[j, 1], P[j, 2])
    if not ((s1 > 0.0 and s2 < 0.0) or (s1 < 0.0 and s2 > 0.0)):
        return False
    e1 = _orient(P[i, 0], P[i, 1], P[i, 2], P[j, 0], P[j, 1], P[j, 2], P[a, 0], P[a, 1],
                 P[a, 2], P[b, 0], P[b, 1], P[b, 2])
    e2 = _orient(P[i, 0], P[i, 1], P[i, 2], P[j, 0], P[j, 1], P[j, 2], P[b, 0], P[b, 1],
                 P[b, 2], P[c, 0], P[c, 1], P[c, 2])
    e3 = _orient(P[i, 0], P[i, 1], P[i, 2], P[j, 0], P[j, 1], P[j, 2], P[c, 0], P[c, 1],
                 P[c, 2], P[a, 0], P[a, 1], P[a, 2])
    return (e1 > 0.0 and e2 > 0.0 and e3 > 0.0) or (e1 < 0.0 and e2 < 0.0 and e3 < 0.0)


@nb.njit(**_JIT)
def _apart(u, v, cols):
    """Grid (Chebyshev) distance between flat vertex indices u and v."""
    return max(abs(u // cols - v // cols), abs(u % cols - v % cols))


@nb.njit(**_JIT)
def _skip(i, j, a, b, c, cols, ring):
    """Whether the pair is too close in the rest mesh to count: a shared vertex (ring 0), or
    any two of its vertices at most `ring` grid steps apart."""
    if i == a or i == b or i == c or j == a or j == b or j == c:
        return True
    if ring <= 0:
        return False
    near = min(min(_apart(i, a, cols), _apart(i, b, cols)), _apart(i, c, cols))
    near = min(near, min(min(_apart(j, a, cols), _apart(j, b, cols)), _apart(j, c, cols)))
    return near <= ring


@nb.njit(**_JIT)
def _count_crossings(P, E, T, cols, ring):
    """Brute force over every (edge, triangle) pair `_skip` does not leave out."""
    n = 0
    for e in range(E.shape[0]):
        i, j = E[e, 0], E[e, 1]
        for t in range(T.shape[0]):
            a, b, c = T[t, 0], T[t, 1], T[t, 2]
            if not _skip(i, j, a, b, c, cols, ring) and _segment_crosses(P, i, j, a, b, c):
                n += 1
    return n


@nb.njit(**_JIT)
def _cells(P, idx, inv_s, lo, hi):
    """The integer cell box (lo, hi inclusive) of the points P[idx]."""
    for d in range(3):
        mn, mx = P[idx[0], d], P[idx[0], d]
        for k in range(1, idx.shape[0]):
            mn, mx = min(mn, P[idx[k], d]), max(mx, P[idx[k], d])
        lo[d], hi[d] = math.floor(mn * inv_s), math.floor(mx * inv_s)


@nb.njit(**_JIT)
def _bucket(ix, iy, iz, mask):
    return ((ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791)) & mask


@nb.njit(**_JIT)
def _count_crossings_hashed(P, E, T, cols, ring):
    """The pairs `_count_crossings` finds, by a spatial hash of the triangles' boxes: every
    triangle is listed in each bucket its box touches, every edge tests the triangles of the
    buckets its box touches, once each (a stamp per triangle). Buckets may mix cells (a hash):
    that adds candidates, never loses one. Returns (crossing pairs without a shared vertex,
    those of them `_skip` at `ring` keeps): both kinds of a frame in one pass."""
    big = 0.0
    for e in range(E.shape[0]):
        d2 = 0.0
        for d in range(3):
            d2 += (P[E[e, 0], d] - P[E[e, 1], d]) ** 2
        big = max(big, math.sqrt(d2))
    if not big > 0.0:
        return 0, 0
    inv_s = 1.0 / big
    m = 1
    while m < 4 * T.shape[0]:
        m *= 2
    mask = m - 1
    lo, hi = np.empty(3, np.int64), np.empty(3, np.int64)
    start = np.zeros(m + 1, np.int64)
    for t in range(T.shape[0]):  # count, then fill (a counting sort by bucket)
        _cells(P, T[t], inv_s, lo, hi)
        for ix in range(lo[0], hi[0] + 1):
            for iy in range(lo[1], hi[1] + 1):
                for iz in range(lo[2], hi[2] + 1):
                    start[_bucket(ix, iy, iz, mask) + 1] += 1
    for k in range(m):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    entries = np.empty(start[m], np.int64)
    for t in range(T.shape[0]):
        _cells(P, T[t], inv_s, lo, hi)
        for ix in range(lo[0], hi[0] + 1):
            for iy in range(lo[1], hi[1] + 1):
                for iz in range(lo[2], hi[2] + 1):
                    k = _bucket(ix, iy, iz, mask)
                    entries[fill[k]] = t
                    fill[k] += 1
    stamp = np.full(T.shape[0], -1, np.int64)
    n_all = n = 0
    for e in range(E.shape[0]):
        i, j = E[e, 0], E[e, 1]
        _cells(P, E[e], inv_s, lo, hi)
        for ix in range(lo[0], hi[0] + 1):
            for iy in range(lo[1], hi[1] + 1):
                for iz in range(lo[2], hi[2] + 1):
                    k = _bucket(ix, iy, iz, mask)
                    for q in range(start[k], start[k + 1]):
                        t = entries[q]
                        if stamp[t] == e:
                            continue
                        stamp[t] = e
                        a, b, c = T[t, 0], T[t, 1], T[t, 2]
                        if (not _skip(i, j, a, b, c, cols, 0)
                                and _segment_crosses(P, i, j, a, b, c)):
                            n_all += 1
                            n += not _skip(i, j, a, b, c, cols, ring)
    return n_all, n


def mesh_edges(rows: int, cols: int) -> np.ndarray:
    """The triangulation's edges `(E, 2)`: grid rows, columns and each quad's diagonal
    (r, c)-(r+1, c+1), the split `cloth.triangles` uses."""
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    i = r * cols + c
    out = [np.stack([i[:, :-1].ravel(), i[:, 1:].ravel()], 1),
           np.stack([i[:-1, :].ravel(), i[1:, :].ravel()], 1),
           np.stack([i[:-1, :-1].ravel(), i[1:, 1:].ravel()], 1)]
    return np.concatenate(out).astype(np.int64)


def _points(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3))


def count_crossings(x: np.ndarray, rows: int, cols: int, ring: int = 0) -> int:
    """Edges of the cloth passing through one of its triangles, for `(V, 3)` positions: 0 for
    a cloth that does not pass through itself. Pairs sharing a vertex never count; with
    `ring` >= 1 neither do pairs with two vertices within `ring` grid steps (`ring = 1`: a
    crease folded over its neighbouring quad, which the self-collision response leaves to the
    bending springs, is not a layer passing through another). Every pair is tested (no broad
    phase, so it checks the solver's and `count_crossings_hashed`)."""
    return int(_count_crossings(_points(x), mesh_edges(rows, cols), triangles(rows, cols),
                                cols, ring))


def count_crossings_hashed(x: np.ndarray, rows: int, cols: int, ring: int = 0) -> int:
    """`count_crossings` through a spatial hash: the same count, about linear in the size."""
    return int(frame_crossings(np.asarray(x)[None], rows, cols, ring)[0, 1])


def frame_crossings(frames: np.ndarray, rows: int, cols: int, ring: int = LAYERS,
                    stop_at_first: bool = False) -> np.ndarray:
    """Per frame of `(F, V, 3)` frames, `(F, 2)`: the crossing pairs without a shared vertex
    (creases included) and those further than `ring` apart in the rest mesh (by default one
    layer through another), one hashed pass a frame; with `stop_at_first`, the frames after
    the first with a count at `ring` are left 0."""
    E, T = mesh_edges(rows, cols), triangles(rows, cols)
    out = np.zeros((frames.shape[0], 2), dtype=np.int64)
    for f in range(frames.shape[0]):
        out[f] = _count_crossings_hashed(_points(frames[f]), E, T, cols, ring)
        if stop_at_first and out[f, 1]:
            break
    return out


def first_crossing(frames: np.ndarray, rows: int, cols: int, ring: int = LAYERS
                   ) -> tuple[int, int] | None:
    """(frame, crossing pairs) of the first of `(F, V, 3)` frames where the cloth passes
    through itself (by default one layer through another: `ring = LAYERS`), or None."""
    n = frame_crossings(frames, rows, cols, ring, stop_at_first=True)[:, 1]
    hit = np.flatnonzero(n)
    return (int(hit[0]), int(n[hit[0]])) if hit.size else None
