"""Self-collision of the cloth grid (numba, float64, serial and deterministic).

Proximity, not continuous, collision detection: after a substep every vertex closer than the
collision `thickness` to a triangle of the grid's triangulation (each quad split as
`cloth.triangles` splits it), other than its own rest-mesh neighbourhood, is pushed out to the
thickness and the pair's approaching relative normal velocity is cancelled, with Coulomb
friction from that normal impulse (the ground's law, in the same physical units). In the spirit
of Bridson, Fedkiw and Anderson (2002): an inelastic impulse shared between the vertex and the
triangle's vertices by barycentric weight and inverse mass, so free-free contacts conserve
momentum exactly and pinned vertices (inverse mass 0) never move.

Broad phase: patches of quads whose normal cones show them flat and whose boxes keep apart from
the others' are skipped (`swatch.factory.selfcull`); the rest query a spatial hash of the
vertices (cells at least as wide as any quad's box plus two thicknesses, so a quad's box
touches at most 2 x 2 x 2 cells) with each quad's box grown by the thickness. A cloth that
never comes near itself pays only the patch test. Pairs are
resolved Gauss-Seidel in quad order then bucket order (the vertices' index order): no race,
bit-identical on every run.

Numba's cache does not follow calls across modules: after editing this file or `selfcull`,
delete the cached `kernels.*` (and the models' chunk loops') `.nbi`/`.nbc` files under
`__pycache__`, or the solver keeps running the previously compiled version.

Which side a vertex belongs on is read from the state at the start of the substep
(`x - dts v`, exact for free vertices after Euler and the strain limit), so a vertex that
crossed a triangle within the substep but is still within the thickness is put back on the
side it came from.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from swatch.factory.selfcull import active_quads

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@nb.njit(**_JIT)
def _closest_bary(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Barycentric weights of the point of triangle abc closest to p (the Voronoi regions of
    the vertices, edges and face, in turn)."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return 1.0, 0.0, 0.0
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return 0.0, 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        return 1.0 - t, t, 0.0
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return 0.0, 0.0, 1.0
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6)
        return 1.0 - t, 0.0, t
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return 0.0, 1.0 - t, t
    den = va + vb + vc
    if den == 0.0:  # a degenerate triangle: its first vertex stands for it
        return 1.0, 0.0, 0.0
    v = vb / den
    w = vc / den
    return 1.0 - v - w, v, w


@nb.njit(**_JIT)
def _normal(X, ia, ja, ib, jb, ic, jc):
    """Unit normal (b - a) x (c - a) of a triangle of X (zeros if degenerate)."""
    ux = X[0, ib, jb] - X[0, ia, ja]
    uy = X[1, ib, jb] - X[1, ia, ja]
    uz = X[2, ib, jb] - X[2, ia, ja]
    wx = X[0, ic, jc] - X[0, ia, ja]
    wy = X[1, ic, jc] - X[1, ia, ja]
    wz = X[2, ic, jc] - X[2, ia, ja]
    nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
    ln = math.sqrt(nx * nx + ny * ny + nz * nz)
    if ln == 0.0:
        return 0.0, 0.0, 0.0
    return nx / ln, ny / ln, nz / ln


@nb.njit(**_JIT)
def _resolve(X, V, free, dt, thk, mu, pr, pc, w, nx, ny, nz):
    """Resolve one proximity of four grid vertices (pr[k], pc[k]) whose weighted sum
    `d = sum w_k x_k` (weights summing to 0: vertex minus triangle point, or edge point minus
    edge point) is the pair's separation, along unit n. n is turned to the side the pair was
    on at the start of the substep (`x - dt v`); the separation is pushed out to thk, an
    approaching relative normal velocity cancelled, then Coulomb friction. Each change is
    `m_k w_k s` (m_k the inverse mass: 1 free, 0 pinned), equal and opposite."""
    side = 0.0
    now = 0.0
    for k in range(4):
        r, c = pr[k], pc[k]
        side += w[k] * ((X[0, r, c] - dt * V[0, r, c]) * nx + (X[1, r, c] - dt * V[1, r, c]) * ny
                        + (X[2, r, c] - dt * V[2, r, c]) * nz)
        now += w[k] * (X[0, r, c] * nx + X[1, r, c] * ny + X[2, r, c] * nz)
    if side < 0.0 or (side == 0.0 and now < 0.0):
        nx, ny, nz, now = -nx, -ny, -nz, -now
    den = 0.0
    for k in range(4):
        den += w[k] * w[k] * (1.0 if free[pr[k], pc[k]] else 0.0)
    if den == 0.0:
        return
    if now < thk:  # push apart to the thickness, mass-weighted: the centre of mass stays
        _share(X, free, pr, pc, w, (thk - now) / den, nx, ny, nz)
    rx = ry = rz = 0.0
    for k in range(4):
        rx += w[k] * V[0, pr[k], pc[k]]
        ry += w[k] * V[1, pr[k], pc[k]]
        rz += w[k] * V[2, pr[k], pc[k]]
    vn = rx * nx + ry * ny + rz * nz
    if vn >= 0.0:
        return
    _share(V, free, pr, pc, w, -vn / den, nx, ny, nz)
    if mu > 0.0:  # Coulomb: remove at most mu |vn| of the relative tangential velocity
        tx, ty, tz = rx - vn * nx, ry - vn * ny, rz - vn * nz
        vt = math.sqrt(tx * tx + ty * ty + tz * tz)
        if vt > 0.0:
            f = 1.0 if mu * -vn >= vt else mu * -vn / vt
            _share(V, free, pr, pc, w, -f / den, tx, ty, tz)


@nb.njit(**_JIT)
def _share(Y, free, pr, pc, w, s, nx, ny, nz):
    """Y_k += m_k w_k s n: changes the pair's separation sum w_k Y_k by s (sum m_k w_k^2) n
    and, the weights summing to zero, the total of the free vertices by nothing."""
    for k in range(4):
        if free[pr[k], pc[k]]:
            g = w[k] * s
            Y[0, pr[k], pc[k]] += g * nx
            Y[1, pr[k], pc[k]] += g * ny
            Y[2, pr[k], pc[k]] += g * nz


@nb.njit(**_JIT)
def _vertex_triangle(X, V, free, dt, thk, mu, respond, flags, pr, pc, w):
    """Vertex (pr[0], pc[0]) against the triangle of vertices 1-3. Returns 1 if they are
    closer than `thk` (resolving it along the face normal if `respond`), else 0; sets
    `flags` at the vertex when in contact. `w` is scratch for the weights."""
    p0, p1, p2 = X[0, pr[0], pc[0]], X[1, pr[0], pc[0]], X[2, pr[0], pc[0]]
    ia, ja, ib, jb, ic, jc = pr[1], pc[1], pr[2], pc[2], pr[3], pc[3]
    wa, wb, wc = _closest_bary(p0, p1, p2, X[0, ia, ja], X[1, ia, ja], X[2, ia, ja],
                               X[0, ib, jb], X[1, ib, jb], X[2, ib, jb],
                               X[0, ic, jc], X[1, ic, jc], X[2, ic, jc])
    ex = p0 - (wa * X[0, ia, ja] + wb * X[0, ib, jb] + wc * X[0, ic, jc])
    ey = p1 - (wa * X[1, ia, ja] + wb * X[1, ib, jb] + wc * X[1, ic, jc])
    ez = p2 - (wa * X[2, ia, ja] + wb * X[2, ib, jb] + wc * X[2, ic, jc])
    if not ex * ex + ey * ey + ez * ez < thk * thk:
        return 0
    flags[pr[0], pc[0]] = True
    if not respond:
        return 1
    nx, ny, nz = _normal(X, ia, ja, ib, jb, ic, jc)
    if nx == 0.0 and ny == 0.0 and nz == 0.0:
        return 1
    w[0], w[1], w[2], w[3] = 1.0, -wa, -wb, -wc
    _resolve(X, V, free, dt, thk, mu, pr, pc, w, nx, ny, nz)
    return 1


@nb.njit(**_JIT)
def _segment_params(ux, uy, uz, vx, vy, vz, rx, ry, rz):
    """Parameters (s, t) in [0, 1] of the closest points of segments p + s u and q + t v,
    r = p - q (clamped, the degenerate cases included)."""
    a = ux * ux + uy * uy + uz * uz
    e = vx * vx + vy * vy + vz * vz
    f = vx * rx + vy * ry + vz * rz
    c = ux * rx + uy * ry + uz * rz
    b = ux * vx + uy * vy + uz * vz
    den = a * e - b * b
    s = min(max((b * f - c * e) / den, 0.0), 1.0) if den > 1e-30 * a * e else 0.0
    t = (b * s + f) / e
    if t < 0.0:
        t, s = 0.0, min(max(-c / a, 0.0), 1.0)
    elif t > 1.0:
        t, s = 1.0, min(max((b - c) / a, 0.0), 1.0)
    return s, t


@nb.njit(**_JIT)
def _edge_edge(X, V, free, dt, thk, mu, pr, pc, w):
    """Edge of vertices 0-1 against edge 2-3: resolved along the line between their closest
    points when closer than thk; returns 1 then, else 0."""
    i0, j0, i1, j1 = pr[0], pc[0], pr[1], pc[1]
    i2, j2, i3, j3 = pr[2], pc[2], pr[3], pc[3]
    for d in range(3):  # cheap reject: the segments' boxes, grown by thk, apart
        if (min(X[d, i0, j0], X[d, i1, j1]) > max(X[d, i2, j2], X[d, i3, j3]) + thk
                or min(X[d, i2, j2], X[d, i3, j3]) > max(X[d, i0, j0], X[d, i1, j1]) + thk):
            return 0
    x, y, z = X[0], X[1], X[2]
    ux, vx, rx = x[i1, j1] - x[i0, j0], x[i3, j3] - x[i2, j2], x[i0, j0] - x[i2, j2]
    uy, vy, ry = y[i1, j1] - y[i0, j0], y[i3, j3] - y[i2, j2], y[i0, j0] - y[i2, j2]
    uz, vz, rz = z[i1, j1] - z[i0, j0], z[i3, j3] - z[i2, j2], z[i0, j0] - z[i2, j2]
    s, t = _segment_params(ux, uy, uz, vx, vy, vz, rx, ry, rz)
    ex, ey, ez = rx + s * ux - t * vx, ry + s * uy - t * vy, rz + s * uz - t * vz
    d2 = ex * ex + ey * ey + ez * ez
    if not d2 < thk * thk:
        return 0
    if d2 > 0.0:
        ln = math.sqrt(d2)
        nx, ny, nz = ex / ln, ey / ln, ez / ln
    else:  # touching: the common normal of the two edges
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        ln = math.sqrt(nx * nx + ny * ny + nz * nz)
        if ln == 0.0:
            return 1
        nx, ny, nz = nx / ln, ny / ln, nz / ln
    w[0], w[1], w[2], w[3] = 1.0 - s, s, t - 1.0, -t
    _resolve(X, V, free, dt, thk, mu, pr, pc, w, nx, ny, nz)
    return 1


#: a vertex's edges in the triangulation (row, column offsets), and a quad's five edges
_STAR = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (-1, -1))
_QUAD_EDGES = ((0, 0, 0, 1), (0, 0, 1, 0), (0, 0, 1, 1), (1, 0, 1, 1), (0, 1, 1, 1))


@nb.njit(**_JIT)
def _edges_near(X, V, free, dt, thk, mu, pr, pc, r, c, er, ec, w):
    """The edges of vertex (pr, pc) against the five edges of quad (r, c): edge-edge
    proximities a vertex-triangle test misses (edges crossing edge-on, free borders)."""
    R, C = X.shape[1], X.shape[2]
    hits = 0
    for q in range(6):
        r2, c2 = pr + _STAR[q][0], pc + _STAR[q][1]
        if not (0 <= r2 < R and 0 <= c2 < C):
            continue
        for e in range(5):
            er[0], ec[0], er[1], ec[1] = pr, pc, r2, c2
            er[2], ec[2] = r + _QUAD_EDGES[e][0], c + _QUAD_EDGES[e][1]
            er[3], ec[3] = r + _QUAD_EDGES[e][2], c + _QUAD_EDGES[e][3]
            hits += _edge_edge(X, V, free, dt, thk, mu, er, ec, w)
    return hits


@nb.njit(**_JIT)
def _cell_hash(ix, iy, iz, mask):
    """Bucket of integer cell (ix, iy, iz): three large primes, xor (Teschner et al. 2003)."""
    return ((ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791)) & mask


@nb.njit(**_JIT)
def _largest_box(X, thk):
    """The largest side of any quad's bounding box grown by thk: the hash's cell size, so a
    grown box touches at most two cells along each axis."""
    R, C = X.shape[1], X.shape[2]
    big = 0.0
    for d in range(3):
        x = X[d]
        for r in range(R - 1):
            for c in range(C - 1):
                lo = min(min(x[r, c], x[r, c + 1]), min(x[r + 1, c], x[r + 1, c + 1]))
                hi = max(max(x[r, c], x[r, c + 1]), max(x[r + 1, c], x[r + 1, c + 1]))
                big = max(big, hi - lo)
    return big + 2.0 * thk


@nb.njit(**_JIT)
def _hash_vertices(X, inv_s, mask, active):
    """Counting sort by cell hash of the vertices of `active` quads (the only ones an active
    quad can meet: `selfcull`). Bucket k holds sorted entries start[k]:start[k+1] (ascending
    vertex index); per entry its row, column and integer cell (`E[0:2]`, `E[2:5]`), so a
    query reads one contiguous run."""
    R, C = X.shape[1], X.shape[2]
    n = R * C
    cell = np.empty((3, n), dtype=np.int64)
    keys = np.full(n, -1, dtype=np.int64)
    start = np.zeros(mask + 2, dtype=np.int64)
    for i in range(n):
        r, c = i // C, i % C
        if not (active[min(r, R - 2), min(c, C - 2)] or active[max(r - 1, 0), min(c, C - 2)]
                or active[min(r, R - 2), max(c - 1, 0)] or active[max(r - 1, 0), max(c - 1, 0)]):
            continue
        for d in range(3):
            cell[d, i] = np.int64(math.floor(X[d, r, c] * inv_s))
        k = _cell_hash(cell[0, i], cell[1, i], cell[2, i], mask)
        keys[i] = k
        start[k + 1] += 1
    for k in range(mask + 1):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    E = np.empty((start[mask + 1], 5), dtype=np.int64)
    for i in range(n):
        if keys[i] < 0:
            continue
        q = fill[keys[i]]
        fill[keys[i]] += 1
        E[q, 0], E[q, 1] = i // C, i % C
        E[q, 2], E[q, 3], E[q, 4] = cell[0, i], cell[1, i], cell[2, i]
    return start, E


@nb.njit(**_JIT)
def _sweep(X, V, free, dt, thk, mu, respond, flags, active):
    """Every vertex against every non-neighbour quad marked `active` whose box (grown by thk)
    holds it; returns the number of pairs closer than thk. `respond=False` only marks `flags`
    (the VTK contact flag)."""
    R, C = X.shape[1], X.shape[2]
    big = _largest_box(X, thk)
    if not (big < math.inf and big > 0.0):  # a non-finite state: the solver's check says so
        return 0
    inv_s = 1.0 / big
    mask = 1
    while mask < 2 * R * C:
        mask *= 2
    mask -= 1
    start, E = _hash_vertices(X, inv_s, mask, active)
    t1r = np.empty(4, dtype=np.int64)
    t1c = np.empty(4, dtype=np.int64)
    t2r = np.empty(4, dtype=np.int64)
    t2c = np.empty(4, dtype=np.int64)
    er = np.empty(4, dtype=np.int64)
    ec = np.empty(4, dtype=np.int64)
    w = np.empty(4)
    x0, x1, x2 = X[0], X[1], X[2]
    hits = 0
    for r in range(R - 1):
        for c in range(C - 1):
            if not active[r, c]:
                continue
            lo0 = min(min(x0[r, c], x0[r, c + 1]), min(x0[r + 1, c], x0[r + 1, c + 1])) - thk
            hi0 = max(max(x0[r, c], x0[r, c + 1]), max(x0[r + 1, c], x0[r + 1, c + 1])) + thk
            lo1 = min(min(x1[r, c], x1[r, c + 1]), min(x1[r + 1, c], x1[r + 1, c + 1])) - thk
            hi1 = max(max(x1[r, c], x1[r, c + 1]), max(x1[r + 1, c], x1[r + 1, c + 1])) + thk
            lo2 = min(min(x2[r, c], x2[r, c + 1]), min(x2[r + 1, c], x2[r + 1, c + 1])) - thk
            hi2 = max(max(x2[r, c], x2[r, c + 1]), max(x2[r + 1, c], x2[r + 1, c + 1])) + thk
            a0, b0 = np.int64(math.floor(lo0 * inv_s)), np.int64(math.floor(hi0 * inv_s))
            a1, b1 = np.int64(math.floor(lo1 * inv_s)), np.int64(math.floor(hi1 * inv_s))
            a2, b2 = np.int64(math.floor(lo2 * inv_s)), np.int64(math.floor(hi2 * inv_s))
            for i0 in range(a0, min(b0, a0 + 1) + 1):
                for i1 in range(a1, min(b1, a1 + 1) + 1):
                    for i2 in range(a2, min(b2, a2 + 1) + 1):
                        k = _cell_hash(i0, i1, i2, mask)
                        for it in range(start[k], start[k + 1]):
                            pr, pc = E[it, 0], E[it, 1]
                            # the vertex, its triangles and their 1-ring are excluded; an
                            # entry of another cell in this bucket is not this cell's
                            if ((r - 1 <= pr <= r + 2 and c - 1 <= pc <= c + 2)
                                    or E[it, 2] != i0 or E[it, 3] != i1 or E[it, 4] != i2):
                                continue
                            if not (lo0 <= x0[pr, pc] <= hi0 and lo1 <= x1[pr, pc] <= hi1
                                    and lo2 <= x2[pr, pc] <= hi2):
                                continue
                            # the quad's two triangles, split as cloth.triangles splits it
                            t1r[0], t1c[0], t1r[1], t1c[1] = pr, pc, r, c
                            t1r[2], t1c[2], t1r[3], t1c[3] = r, c + 1, r + 1, c + 1
                            t2r[0], t2c[0], t2r[1], t2c[1] = pr, pc, r, c
                            t2r[2], t2c[2], t2r[3], t2c[3] = r + 1, c + 1, r + 1, c
                            hits += _vertex_triangle(X, V, free, dt, thk, mu, respond, flags,
                                                     t1r, t1c, w)
                            hits += _vertex_triangle(X, V, free, dt, thk, mu, respond, flags,
                                                     t2r, t2c, w)
                            if respond:
                                hits += _edges_near(X, V, free, dt, thk, mu, pr, pc, r, c,
                                                    er, ec, w)
    return hits


@nb.njit(**_JIT)
def _self_collide(X, V, free, dt, thk, mu):
    """The solver's self-collision pass over one substep's end state (in place); returns the
    number of vertex-triangle contacts resolved."""
    R, C = X.shape[1], X.shape[2]
    active = np.empty((R - 1, C - 1), dtype=np.bool_)
    if active_quads(X, thk, active) == 0:  # smooth and apart from itself: nothing to test
        return 0
    flags = np.zeros((R, C), dtype=np.bool_)
    return _sweep(X, V, free, dt, thk, mu, True, flags, active)


def contact_flags(x: np.ndarray, rows: int, cols: int, thickness: float,
                  cull: bool = False) -> np.ndarray:
    """Boolean `(V,)`: vertices within `thickness` of a triangle outside their rest-mesh
    neighbourhood (what the solver's self-collision acts on), for `(V, 3)` positions; every
    quad tested, or with `cull` only those the solver's patch culling leaves."""
    X = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(rows, cols, 3)
                             .transpose(2, 0, 1))
    flags = np.zeros((rows, cols), dtype=np.bool_)
    free = np.ones((rows, cols), dtype=np.bool_)
    active = np.ones((rows - 1, cols - 1), dtype=np.bool_)  # every quad: exact, no culling
    if cull:
        active_quads(X, float(thickness), active)
    _sweep(X, np.zeros_like(X), free, 0.0, float(thickness), 0.0, False, flags, active)
    return flags.reshape(-1)
