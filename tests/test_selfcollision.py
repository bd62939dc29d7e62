"""Self-collision (swatch/factory/selfcollide.py): a folded cloth never passes through itself
and keeps its layers apart, without it the same scene does; the response alone conserves
momentum, never moves a pinned vertex and applies Coulomb friction in physical units; off, the
solver reproduces the trajectories of the code before self-collision existed, bit for bit.

Identical on 1 and 2 ranks: a scene is simulated whole by one rank (generation is per scene,
the solver serial and deterministic), so what tests/test_generate_mpi.py checks for every
scene (shards of `mpiexec -n 2` equal to the serial run's) covers self-collision scenes too.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from swatch.factory import cloth
from swatch.factory import shards as sh
from swatch.factory.config import load_config
from swatch.factory.crossings import LAYERS, count_crossings, count_crossings_hashed, first_crossing
from swatch.factory.scene import Scene, SceneError
from swatch.factory.selfcollide import _self_collide, _vertex_triangle, contact_flags
from swatch.factory.solver import simulate, to_soa

R = C = 12
H = 0.025
THK = 0.005
DATA = Path(__file__).parent / "data"


def folded(rows: int, cols: int, h: float, s1: float, rho: float, alpha: float) -> np.ndarray:
    """A horizontal cloth folded over onto itself, `(V, 3)`: rows run flat along -y to arc
    length s1 (the lower layer, z = 0), turn through an arc of radius rho by pi - alpha, and
    run back straight over the lower layer, rising at alpha (the upper layer)."""
    turn = math.pi - alpha
    end_y, end_z = -s1 - rho * math.sin(turn), rho * (1 - math.cos(turn))
    out = np.zeros((rows, cols, 3))
    out[..., 0] = (np.arange(cols) - (cols - 1) / 2) * h
    for r in range(rows):
        s = r * h
        if s <= s1:
            y, z = -s, 0.0
        elif s <= s1 + rho * turn:
            phi = (s - s1) / rho
            y, z = -s1 - rho * math.sin(phi), rho * (1 - math.cos(phi))
        else:
            u = s - s1 - rho * turn
            y, z = end_y + u * math.cos(alpha), end_z + u * math.sin(alpha)
        out[r, :, 1], out[r, :, 2] = y, z
    return out.reshape(-1, 3)


def fold_scene(**kw) -> tuple[Scene, np.ndarray, np.ndarray]:
    """The folded cloth with its upper layer thrown down onto the lower one at 1.5 m/s."""
    s1, rho = 5 * H, H
    x0 = folded(R, C, H, s1, rho, 0.3)
    v0 = np.zeros_like(x0)
    upper = np.repeat(np.arange(R) * H, C) > s1 + rho * (math.pi - 0.3)
    v0[upper, 2] = -1.5
    base = dict(rows=R, cols=C, spacing=H, pin="none", orientation="horizontal",
                n_steps=150, save_every=1, thickness=THK, self_friction=0.3)
    return Scene(**{**base, **kw}), x0, v0


# ---------------------------------------------------------------------------- the checks
def _segment_distance(p, a, b):
    ab = b - a
    t = np.clip(np.einsum("vtk,tk->vt", p - a, ab) / np.einsum("tk,tk->t", ab, ab), 0, 1)
    return np.linalg.norm(p - a - t[..., None] * ab, axis=-1)


def vertex_gaps(x: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Per vertex, its distance to the nearest triangle outside its rest-mesh neighbourhood
    (the vertex, its triangles and their 1-ring), brute force over every pair."""
    tri = cloth.triangles(rows, cols)
    a, b, c = x[tri[:, 0]], x[tri[:, 1]], x[tri[:, 2]]
    p = x[:, None, :]
    n = np.cross(b - a, c - a)
    w = p - a
    e0, e1 = b - a, c - a
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = np.einsum("vtk,tk->vt", w, e0), np.einsum("vtk,tk->vt", w, e1)
    den = d00 * d11 - d01 * d01
    bb, cc = (d11 * d20 - d01 * d21) / den, (d00 * d21 - d01 * d20) / den
    inside = (bb >= 0) & (cc >= 0) & (bb + cc <= 1)
    plane = np.abs(np.einsum("vtk,tk->vt", w, n)) / np.linalg.norm(n, axis=1)
    edge = np.minimum(np.minimum(_segment_distance(p, a, b), _segment_distance(p, b, c)),
                      _segment_distance(p, c, a))
    dist = np.where(inside, plane, edge)
    nq = (rows - 1) * (cols - 1)
    qr, qc = np.divmod(np.arange(len(tri)) % nq, cols - 1)
    vr, vc = np.divmod(np.arange(rows * cols), cols)
    near = ((vr[:, None] >= qr - 1) & (vr[:, None] <= qr + 2) & (vc[:, None] >= qc - 1)
            & (vc[:, None] <= qc + 2))
    return np.where(near, np.inf, dist).min(1)


def layer_gap(x: np.ndarray, rows: int, cols: int) -> float:
    return float(vertex_gaps(x, rows, cols).min())


def test_crossing_check_sees_a_cloth_folded_through_itself():
    assert count_crossings(folded(R, C, H, 5 * H, H, 0.3), R, C) == 0
    assert count_crossings(folded(16, C, H, 5 * H, H, -0.7), 16, C) > 0


# ---------------------------------------------------------------------------- the scenes
def test_a_folded_cloth_never_passes_through_itself():
    scene, x0, v0 = fold_scene(self_collision=True)
    tr = simulate(scene, x0, v0)
    assert [f for f, x in enumerate(tr.x) if count_crossings(x, R, C)] == []
    gaps = [layer_gap(x, R, C) for x in tr.x]
    assert min(gaps) >= 0.5 * THK
    assert min(gaps) < 1.5 * THK  # the layers did meet: the response acted


def test_self_collision_runs_are_bit_identical():
    """Serial Gauss-Seidel in a fixed order: the same scene twice gives the same bits (so the
    shards of any rank count match, as tests/test_generate_mpi.py checks for every scene)."""
    scene, x0, v0 = fold_scene(self_collision=True, n_steps=80, save_every=8)
    a, b = simulate(scene, x0, v0), simulate(scene, x0, v0)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.v, b.v)


def test_without_self_collision_the_same_cloth_passes_through():
    scene, x0, v0 = fold_scene(self_collision=False)
    tr = simulate(scene, x0, v0)
    crossing = [f for f, x in enumerate(tr.x) if count_crossings(x, R, C)]
    assert len(crossing) > 10
    assert min(layer_gap(x, R, C) for x in tr.x[::5]) < 0.5 * THK


def test_a_fold_dropped_on_the_ground_rests_on_itself():
    """Gravity folds the upper layer down onto the lower one lying on the ground: with
    self-collision it comes to rest a thickness above it, without it lies in it."""
    x0 = folded(R, C, H, 5 * H, H, 0.4)
    scene = Scene(rows=R, cols=C, spacing=H, pin="none", orientation="horizontal",
                  ground=True, ground_height=-0.001, friction=0.3, n_steps=2000,
                  save_every=100, thickness=THK)
    on = simulate(scene.replace(self_collision=True), x0)
    off = simulate(scene, x0)
    assert min(layer_gap(x, R, C) for x in on.x) >= 0.5 * THK
    assert layer_gap(off.x[-1], R, C) < 0.1 * THK
    speed = np.linalg.norm(on.v, axis=2).max(1)  # the contact adds no jitter: the fold
    assert speed[len(speed) // 2:].max() < 0.2 * speed.max()  # settles as it does without


def test_a_hanging_cloth_that_never_touches_itself_is_unchanged():
    """The rest-mesh exclusion leaves a cloth without contacts exactly alone."""
    scene = Scene(rows=R, cols=C, pin="two_corners", perturbation=0.05, n_steps=300,
                  save_every=50, thickness=0.4 * 0.025)
    off = simulate(scene)
    on = simulate(scene.replace(self_collision=True))
    np.testing.assert_array_equal(on.x, off.x)
    assert not contact_flags(on.x[-1], R, C, scene.thickness).any()


# ---------------------------------------------------------------------------- the response
def _momentum(V: np.ndarray) -> np.ndarray:
    return V.reshape(3, -1).sum(1)


def test_the_response_alone_conserves_momentum():
    """Two layers moving into each other (no gravity, wind, colliders or pins): the
    self-collision pass changes velocities and positions, never the total momentum or the
    centre of mass."""
    scene, x0, v0 = fold_scene(gravity=(0.0, 0.0, 0.0), damping=0.0, n_steps=60,
                               save_every=1)
    tr = simulate(scene, x0, v0)  # the collision-free approach, to states in contact
    free = np.ones((R, C), dtype=bool)
    touching = [f for f, x in enumerate(tr.x) if layer_gap(x, R, C) < THK]
    assert len(touching) > 5
    for f in touching[::4]:
        X, V = to_soa(tr.x[f], R, C), to_soa(tr.v[f], R, C)
        X1, V1 = X.copy(), V.copy()
        hits = _self_collide(X1, V1, free, scene.dt, THK, 0.3)
        assert hits > 0 and not np.array_equal(V1, V)
        scale = np.abs(V).sum()
        np.testing.assert_allclose(_momentum(V1), _momentum(V), rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(_momentum(X1), _momentum(X), rtol=0,
                                   atol=1e-12 * np.abs(X).sum())


def test_a_whole_run_with_contacts_conserves_momentum():
    scene, x0, v0 = fold_scene(gravity=(0.0, 0.0, 0.0), damping=0.0, self_collision=True)
    tr = simulate(scene, x0, v0)
    p = tr.v.sum(1)
    np.testing.assert_allclose(p, np.broadcast_to(p[0], p.shape), rtol=0,
                               atol=1e-12 * np.abs(tr.v[0]).sum())


def _pair(vn: float, vt: float, mu: float, pinned_triangle: bool):
    """A vertex THK/2 above the centroid of triangle (0,0),(0,1),(1,1) of a 4x4 grid, moving
    at (vt, 0, vn), the grid's other vertices far away; one resolved pair."""
    X = np.zeros((3, 4, 4))
    X[0] = np.arange(4)[None, :] * 10.0
    X[1] = -np.arange(4)[:, None] * 10.0
    X[:, 0, 0], X[:, 0, 1], X[:, 1, 1] = (0, 0, 0), (H, 0, 0), (H, -H, 0)
    X[:, 3, 3] = (2 * H / 3, -H / 3, THK / 2)
    V = np.zeros_like(X)
    V[:, 3, 3] = (vt, 0.0, vn)
    free = np.ones((4, 4), dtype=bool)
    if pinned_triangle:
        free[0, 0] = free[0, 1] = free[1, 1] = False
    flags = np.zeros((4, 4), dtype=bool)
    pr, pc = np.array([3, 0, 0, 1]), np.array([3, 0, 1, 1])
    X0, V0 = X.copy(), V.copy()
    assert _vertex_triangle(X, V, free, 1e-3, THK, mu, True, flags, pr, pc, np.empty(4)) == 1
    return X0, V0, X, V


def test_pinned_vertices_do_not_move_and_the_free_one_takes_it_all():
    X0, V0, X, V = _pair(-1.0, 0.0, 0.0, pinned_triangle=True)
    for r, c in ((0, 0), (0, 1), (1, 1)):
        assert np.array_equal(X[:, r, c], X0[:, r, c]) and np.array_equal(V[:, r, c], V0[:, r, c])
    assert X[2, 3, 3] == pytest.approx(THK, rel=1e-12)
    assert V[2, 3, 3] == pytest.approx(0.0, abs=1e-15)


def test_friction_between_layers_is_coulomb_with_the_normal_impulse():
    """mu |dv_n| of the tangential velocity is removed (all of it when that is less): the
    ground's law, so the same physical units."""
    _, _, _, V = _pair(-1.0, 0.5, 0.2, pinned_triangle=True)
    assert V[0, 3, 3] == pytest.approx(0.5 - 0.2 * 1.0, rel=1e-12)
    _, _, _, V = _pair(-1.0, 0.5, 0.8, pinned_triangle=True)
    assert V[0, 3, 3] == pytest.approx(0.0, abs=1e-15)
    # free-free: the relative tangential velocity drops by mu |dv_n|, momentum kept
    _, V0, _, V = _pair(-1.0, 0.5, 0.2, pinned_triangle=False)
    w = np.array([1 / 3, 1 / 3, 1 / 3])
    rel = V[0, 3, 3] - (w[0] * V[0, 0, 0] + w[1] * V[0, 0, 1] + w[2] * V[0, 1, 1])
    assert rel == pytest.approx(0.5 - 0.2 * 1.0, rel=1e-12)
    np.testing.assert_allclose(_momentum(V), _momentum(V0), atol=1e-15)


def _segments_gap(p0, p1, q0, q1, n=401) -> float:
    t = np.linspace(0, 1, n)[:, None]
    a, b = p0 + t * (p1 - p0), q0 + t * (q1 - q0)
    return float(np.linalg.norm(a[:, None] - b[None], axis=-1).min())


def test_free_borders_crossing_edge_on_are_kept_apart():
    """Two hanging sheets at 20 degrees whose free borders cross half a thickness apart, every
    vertex over a thickness from the other sheet's triangles (the vertex-triangle contact flag
    sees nothing): the edge-edge test pushes the borders apart to the thickness and stops
    their approach, keeping the momentum."""
    a, b = H / 2, 0.97 * THK
    X = np.zeros((3, 4, 2))
    X[:, 0, 0], X[:, 0, 1] = (0, 0, 0), (H, 0, 0)  # border A, sheet A hangs below it
    X[:, 1, 0], X[:, 1, 1] = (0, 0, -H), (H, 0, -H)
    X[:, 3, 0], X[:, 3, 1] = (H / 2 - a, -b, THK / 2), (H / 2 + a, b, THK / 2)  # border B
    X[:, 2] = X[:, 3] + np.array([0, 0, H])[:, None]  # sheet B stands above it
    V = np.zeros_like(X)
    V[2, 2:] = -1.0  # sheet B moving down onto border A
    assert not contact_flags(X.transpose(1, 2, 0).reshape(-1, 3), 4, 2, THK).any()
    X1, V1 = X.copy(), V.copy()
    assert _self_collide(X1, V1, np.ones((4, 2), dtype=bool), 1e-3, THK, 0.0) > 0
    gap = _segments_gap(X1[:, 0, 0], X1[:, 0, 1], X1[:, 3, 0], X1[:, 3, 1])
    assert gap >= 0.99 * THK
    assert V1[2, 3].mean() - V1[2, 0].mean() >= -1e-12
    np.testing.assert_allclose(_momentum(V1), _momentum(V), atol=1e-14)


def test_contact_flags_match_the_brute_force_distance():
    scene, x0, v0 = fold_scene(self_collision=True)
    tr = simulate(scene, x0, v0)
    for x in tr.x[::10]:
        for thk in (THK, 2 * THK):
            flags = contact_flags(x, R, C, thk)
            np.testing.assert_array_equal(flags, vertex_gaps(x, R, C) < thk)
    assert any(contact_flags(x, R, C, 2 * THK).any() for x in tr.x)


def test_patch_culling_never_drops_a_contact():
    """The normal-cone patch culling (`selfcull`) skips only quads with no contact: on every
    frame of scenes that fold, drape and rest on themselves, the culled test finds exactly
    the contacts of the exhaustive one, and it does skip work (a flat cloth: every quad)."""
    from swatch.factory.selfcull import active_quads

    scene, x0, v0 = fold_scene(self_collision=True, n_steps=150, save_every=3)
    frames = list(simulate(scene, x0, v0).x)
    x0 = folded(R, C, H, 5 * H, H, 0.4)
    resting = Scene(rows=R, cols=C, spacing=H, pin="none", orientation="horizontal",
                    ground=True, ground_height=-0.001, friction=0.3, n_steps=600,
                    save_every=20, thickness=THK, self_collision=True)
    frames += list(simulate(resting, x0).x)
    n = 0
    for x in frames:
        for thk in (THK, 2 * THK):
            full = contact_flags(x, R, C, thk)
            np.testing.assert_array_equal(contact_flags(x, R, C, thk, cull=True), full)
            n += int(full.any())
    assert n > 20
    flat = to_soa(cloth.initial_positions(Scene(rows=R, cols=C, perturbation=0.05)), R, C)
    assert active_quads(flat, THK, np.empty((R - 1, C - 1), dtype=bool)) == 0


def crumple_scene(**kw) -> Scene:
    """A 16x16 cloth dropped edge-first onto a small sphere resting on the ground: it lands on
    its lower edge, and the rest folds and piles onto itself (the crumple)."""
    rad, bottom = 0.04, -15 * H
    base = dict(rows=16, cols=16, spacing=H, pin="none", orientation="vertical",
                perturbation=0.05, sphere=True, sphere_radius=rad,
                sphere_center=(0.0, 0.0, bottom - 0.01 - rad), ground=True,
                ground_height=bottom - 0.01 - 2 * rad, friction=0.5, n_steps=3000,
                save_every=25, self_collision=True, thickness=THK)
    return Scene(**{**base, **kw})


def test_a_cloth_crumpled_on_a_small_sphere_never_passes_through_itself():
    """Layers never cross (pairs further apart in the rest mesh than the response's excluded
    1-ring); without self-collision the same drop passes through itself in most frames."""
    on = simulate(crumple_scene())
    assert [f for f, x in enumerate(on.x) if count_crossings(x, 16, 16, LAYERS)] == []
    flags = [contact_flags(x, 16, 16, THK).sum() for x in on.x]
    assert sum(f > 0 for f in flags) > 10  # it did fold onto itself
    off = simulate(crumple_scene(self_collision=False))
    assert sum(count_crossings(x, 16, 16, LAYERS) > 0 for x in off.x) > len(off.x) // 2


def test_the_hashed_check_counts_the_brute_force_pairs():
    """On every frame of a cloth swinging through itself (a thickness too thin to hold it)
    and of the fold without self-collision: the hashed and exhaustive counts agree at every
    ring, and `first_crossing` names the first crossing frame."""
    swing = simulate(Scene(rows=12, cols=12, spacing=H, pin="one_corner", n_steps=1500,
                           orientation="horizontal", save_every=50, self_collision=True,
                           thickness=1e-6))
    scene, x0, v0 = fold_scene(self_collision=False, save_every=10)
    for tr in (swing, simulate(scene, x0, v0)):
        rows, cols = tr.scene.rows, tr.scene.cols
        for ring in (0, 1, 2):
            n = [count_crossings(x, rows, cols, ring) for x in tr.x]
            assert n == [count_crossings_hashed(x, rows, cols, ring) for x in tr.x]
        layers = [count_crossings(x, rows, cols, LAYERS) for x in tr.x]
        assert any(layers)
        f = next(i for i, k in enumerate(layers) if k)
        assert first_crossing(tr.x, rows, cols) == (f, layers[f])
    assert first_crossing(swing.x[:1], 12, 12) is None


def test_generation_refuses_a_scene_that_passed_through_itself(tmp_path):
    """A self-colliding scene whose layers cross in a saved frame is rejected, named with the
    frame's step; the scene that holds is written."""
    cfg = load_config({"name": "x", "n_scenes": 2, "scenes_per_shard": 2,
                       "collision": {"self": True}, "convergence": {"check": False}})
    bad = Scene(index=0, rows=12, cols=12, spacing=H, pin="one_corner", n_steps=1500,
                orientation="horizontal", save_every=50, self_collision=True, thickness=1e-6)
    good = bad.replace(index=1, thickness=0.2 * H)
    rec = sh.build_shard(tmp_path, cfg, 0, [bad, good])
    assert rec["scenes"] == [1]
    (why,) = rec["rejected"]
    f, _ = first_crossing(simulate(bad).x, 12, 12)
    assert why["index"] == 0 and why["step"] == 50 * f
    assert "passed through itself" in why["reason"]


def test_verify_counts_the_frames_a_stored_cloth_passes_through_itself(tmp_path, capsys):
    """`swatch verify --crossings` on a dataset without self-collision: it names the scene
    that swings through itself, with its first crossing step, and not the one that does not."""
    from swatch.cli import verify
    from swatch.core.atomic import write_json_atomic

    cfg = load_config({"name": "x", "n_scenes": 2, "scenes_per_shard": 2,
                       "convergence": {"check": False}})
    swing = Scene(index=0, rows=12, cols=12, spacing=H, pin="one_corner", n_steps=1500,
                  orientation="horizontal", save_every=50)
    still = swing.replace(index=1, pin="top_edge", n_steps=200)
    rec = sh.build_shard(tmp_path, cfg, 0, [swing, still])
    write_json_atomic(tmp_path / sh.META_NAME, sh.dataset_meta(cfg, [rec]))
    assert verify.main([str(tmp_path), "--crossings", "--no-progress"]) == 0
    out = capsys.readouterr().out
    f, _ = first_crossing(simulate(swing).x, 12, 12)
    assert "scene 0: layers cross in " in out and f"(first at step {50 * f})" in out
    assert "scene 1:" not in out and "1 of 2 scenes pass through themselves" in out


# ---------------------------------------------------------------------------- off = before
def test_off_reproduces_the_trajectories_from_before_self_collision():
    """tests/data/selfcollision_off_reference.npz comes from commit b479f41 (the solver before
    self-collision; tests/data/make_selfcollision_off_reference.py); the solver with the flag
    off must give the same bits, and the sampler the same scenes."""
    ref = np.load(DATA / "selfcollision_off_reference.npz")
    scenes = [Scene.from_json(s) for s in json.loads(str(ref["scenes"]))]
    import sys

    sys.path.insert(0, str(DATA))
    try:
        from make_selfcollision_off_reference import SCENES
    finally:
        sys.path.remove(str(DATA))
    from swatch.factory.config import load_config
    from swatch.factory.sampler import sample_scene

    cfg = load_config(Path(__file__).parents[1] / "jobs" / "tiny.toml")
    again = SCENES + [sample_scene(cfg, 7, i).replace(n_steps=200, save_every=40)
                      for i in range(3)]
    assert [s.to_json() for s in again] == [s.to_json() for s in scenes]
    for k, s in enumerate(scenes):
        assert not s.self_collision
        tr = simulate(s)
        np.testing.assert_array_equal(tr.x, ref[f"x{k}"])
        np.testing.assert_array_equal(tr.v[-1], ref[f"v{k}"])


# ---------------------------------------------------------------------------- parameters
@pytest.mark.parametrize("kw, name", [
    (dict(thickness=0.0), "thickness"), (dict(thickness=0.03), "thickness"),
    (dict(thickness=math.nan), "thickness"), (dict(self_friction=-0.1), "self_friction"),
    (dict(self_friction=11.0), "self_friction"),
])
def test_bad_self_collision_parameters_are_refused_by_name(kw, name):
    with pytest.raises(SceneError, match=name):
        Scene(self_collision=True, **kw).validate()


def test_scene_json_is_unchanged_without_self_collision():
    s = Scene()
    assert "thickness" not in s.to_json() and "self_collision" not in s.to_json()
    on = s.replace(self_collision=True, thickness=0.004, self_friction=0.1)
    assert Scene.from_json(on.to_json()) == on and Scene.from_json(s.to_json()) == s


# ---------------------------------------------------------------------------- the config
def test_a_config_with_self_collision_draws_the_same_scenes_plus_it():
    """`[collision] self = true` adds the three keys (thickness a fraction of each scene's
    spacing) and changes no other draw; jobs/contact.toml turns it on."""
    from swatch.factory.config import load_config
    from swatch.factory.sampler import sample_scene

    jobs = Path(__file__).parents[1] / "jobs"
    tiny = load_config(jobs / "tiny.toml")
    on = tiny.replace(collision={"self": True, "thickness": [0.1, 0.3], "friction": 0.4})
    assert "collision" not in tiny.to_dict() and on.to_dict()["collision"]["self"] is True
    for i in range(6):
        a, b = sample_scene(tiny, 3, i), sample_scene(on, 3, i)
        assert b.self_collision and 0.1 <= b.thickness / b.spacing <= 0.3
        assert b.self_friction == 0.4
        assert b.replace(self_collision=False, thickness=a.thickness,
                         self_friction=a.self_friction) == a
    contact = load_config(jobs / "contact.toml")
    scenes = [sample_scene(contact, contact.seed, i) for i in range(16)]
    assert all(s.self_collision and s.ground for s in scenes)
    assert {s.pin for s in scenes} == {"none", "handle"} and any(s.sphere for s in scenes)


def test_physics_baselines_run_the_same_self_collision():
    """`physics-dt` and `physics-coarse` build their Scenes from the scene's: self-collision
    on, the thickness kept in metres (below the coarse spacing, so still valid)."""
    from swatch.rollout.baselines import coarse_surrogate, dt_surrogate

    scene = Scene(rows=17, cols=17, pin="none", orientation="horizontal", ground=True,
                  ground_height=-0.1, self_collision=True, thickness=THK, n_steps=20,
                  save_every=10)
    for sur in (dt_surrogate(scene, 2), coarse_surrogate(scene, 2)):
        sc = sur.scene
        assert sc.self_collision and sc.thickness == THK and sc.self_friction == 0.3
        assert sc.thickness < sc.spacing
        simulate(sc.replace(max_stretch=3.0))
