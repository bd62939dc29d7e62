"""Physics tests of the ground-truth solver: conservation, dissipation, equilibrium, agreement
with an independent numpy implementation, determinism, colliders, and input validation."""

import numpy as np
import pytest

from factory import cloth, reference
from factory.scene import Scene, SceneError
from factory.solver import Physics, SolverError, simulate

FREE = dict(gravity=(0.0, 0.0, 0.0), pin="none", damping=0.0, ground=False, sphere=False)


def random_state(scene, seed, pos_noise=0.2, vel=0.5):
    rng = np.random.default_rng(seed)
    x = cloth.initial_positions(scene) + rng.normal(0, pos_noise * scene.spacing,
                                                    (scene.n_vertices, 3))
    v = rng.normal(0, vel, (scene.n_vertices, 3))
    return x, v


def test_momentum_conserved_without_external_forces():
    scene = Scene(rows=12, cols=9, n_steps=2000, save_every=100, spring_damping=0.002, **FREE)
    x0, v0 = random_state(scene, 1)
    v0 += np.array([0.3, -0.2, 0.1])  # non-zero total momentum
    tr = simulate(scene, x0, v0)
    p = scene.mass * tr.v.sum(axis=1)  # (frames, 3)
    drift = np.abs(p - p[0]).max() / np.linalg.norm(p[0])
    assert drift < 1e-9, drift
    # and the springs really did work: the state changed a lot
    assert np.abs(tr.v[-1] - tr.v[0]).max() > 0.05


def mechanical_energy(scene, x, v_now, v_next, springs, k):
    """U(x_n) + 0.5 m v_n . v_{n+1}: the kinetic term at integer time for symplectic Euler.

    In this scheme v_{n+1} is the velocity of the interval [t_n, t_{n+1}] (leapfrog's
    half-step velocity), so v_n . v_{n+1} is the kinetic energy at t_n whose sum with U is
    exactly conserved for linear springs without damping.
    """
    d = x[springs.j] - x[springs.i]
    stretch = np.linalg.norm(d, axis=1) - springs.rest
    u = 0.5 * np.sum(k * stretch**2)
    kin = 0.5 * scene.mass * np.sum(v_now * v_next)
    return u + kin


def test_energy_never_rises_with_damping():
    scene = Scene(rows=10, cols=10, n_steps=1500, save_every=1, spring_damping=0.001,
                  **{**FREE, "damping": 0.8})
    x0, v0 = random_state(scene, 2, pos_noise=0.1, vel=0.2)
    tr = simulate(scene, x0, v0)
    sp = cloth.springs(scene.rows, scene.cols, scene.spacing)
    k = cloth.stiffness_of(scene, sp.family)
    e = np.array([mechanical_energy(scene, tr.x[n], tr.v[n], tr.v[n + 1], sp, k)
                  for n in range(len(tr.x) - 1)])
    rises = np.diff(e)
    assert e[-1] < 0.5 * e[0]  # it really dissipates
    assert rises.max() <= 1e-9 * e[0], (rises.max(), e[0])


def test_cloth_hanging_from_two_corners_settles():
    scene = Scene(rows=8, cols=8, pin="two_corners", damping=6.0, n_steps=15000,
                  save_every=15000)
    tr = simulate(scene)
    free = ~tr.pinned
    residual = np.linalg.norm(tr.a_pre[-1][free], axis=1).max()
    assert residual < 1e-4 * 9.81, residual
    # equilibrium under gravity: it sagged below the pins and is symmetric
    assert tr.x[-1][free, 2].min() < -0.1
    x = tr.x[-1].reshape(8, 8, 3)
    np.testing.assert_allclose(x[:, :, 0], -x[:, ::-1, 0], atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_numba_forces_match_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    rows, cols = int(rng.integers(3, 20)), int(rng.integers(3, 20))
    scene = Scene(rows=rows, cols=cols, spring_damping=0.003, wind="gusty",
                  wind_velocity=(1.0, 0.5, 0.0), wind_drag=0.002, gust_amplitude=0.5,
                  gust_frequency=1.3)
    x, v = random_state(scene, seed)
    t = 0.37
    got = Physics(scene).accel_pre(x, v, t)
    want = reference.accel_pre(scene, x, v, t)
    err = np.abs(got - want).max() / np.abs(want).max()
    assert err < 1e-6, err


def test_trajectory_matches_numpy_reference_with_moving_handle():
    scene = Scene(rows=9, cols=7, pin="handle", handle_amplitude=0.05, handle_frequency=2.0,
                  handle_axis=(1.0, 0.0, 1.0), n_steps=300, save_every=300)
    tr = simulate(scene)
    x_ref, _ = reference.simulate_steps(scene, 300)
    assert np.abs(tr.x[-1] - x_ref).max() < 1e-9 * scene.width + 1e-12
    assert np.abs(tr.x[-1] - tr.x[0]).max() > 0.01  # it moved


def test_same_scene_twice_is_bit_identical():
    scene = Scene(rows=11, cols=13, pin="handle", handle_amplitude=0.03, handle_frequency=1.0,
                  wind="gusty", wind_velocity=(0.0, 2.0, 0.0), wind_drag=0.001,
                  gust_amplitude=0.4, gust_frequency=0.7, perturbation=0.2, sphere=True,
                  sphere_center=(0.0, 0.05, -0.2), sphere_radius=0.06, strain_limit=0.1,
                  n_steps=500, save_every=50, seed=3, index=7)
    a, b = simulate(scene), simulate(scene)
    for name in ("x", "v", "a_pre"):
        assert np.array_equal(getattr(a, name), getattr(b, name))


def test_sphere_and_ground_keep_vertices_outside():
    center = np.array([0.0, -0.1, -0.12])
    radius = 0.07
    scene = Scene(rows=10, cols=10, orientation="horizontal", pin="none", ground=True,
                  ground_height=-0.25, sphere=True, sphere_center=tuple(center),
                  sphere_radius=radius, friction=0.2, n_steps=1500, save_every=5)
    tr = simulate(scene)
    dist = np.linalg.norm(tr.x - center, axis=2)
    assert dist.min() >= radius * (1 - 1e-12)
    assert tr.x[..., 2].min() >= scene.ground_height - 1e-12
    # contact actually happened: some vertices rest on the sphere, others reached the ground
    assert np.isclose(dist[-1], radius, rtol=1e-3).any()
    assert np.isclose(tr.x[-1, :, 2], scene.ground_height, atol=1e-4).any()


def test_recorded_max_stretch_covers_every_step_not_only_saved_frames():
    """The compiled loop records the largest stretch of every state it visits; it equals the
    maximum found by stepping the same scene one step at a time, and saved frames alone (every
    100th step here) would report less: the ground truth's bound for rollouts would be too low."""
    scene = Scene(rows=7, cols=9, n_steps=600, save_every=100, perturbation=0.2, seed=3,
                  k_struct=300.0, k_shear=100.0, k_bend=20.0, damping=0.1)
    tr = simulate(scene)
    ph = Physics(scene)
    x, v = ph.initial_state()
    every = ph.max_stretch(x)
    for n in range(scene.n_steps):
        t = n * scene.dt
        x, v = ph.step(x, v, ph.accel_pre(x, v, t), t)
        every = max(every, ph.max_stretch(x))
    frames = max(ph.max_stretch(xf) for xf in tr.x)
    assert tr.max_stretch == pytest.approx(every, rel=1e-12)
    assert frames < tr.max_stretch - 1e-3


def test_strain_limit_bounds_stretch():
    soft = Scene(rows=10, cols=10, pin="two_corners", k_struct=150.0, k_shear=40.0,
                 k_bend=5.0, damping=2.0, n_steps=1500, save_every=1500, max_stretch=10.0)
    limited = soft.replace(strain_limit=0.1, strain_iterations=8)
    sp = cloth.springs(10, 10, soft.spacing)
    structural = sp.family == 0

    def worst(tr):
        d = np.linalg.norm(tr.x[-1][sp.j] - tr.x[-1][sp.i], axis=1) / sp.rest
        return d[structural].max()

    assert worst(simulate(soft)) > 1.3
    assert worst(simulate(limited)) < 1.12


def test_unstable_scene_raises_with_scene_and_step():
    scene = Scene(rows=10, cols=10, pin="two_corners", k_struct=100.0, k_shear=10.0,
                  k_bend=1.0, max_stretch=1.2, index=42, n_steps=2000)
    with pytest.raises(SolverError, match=r"scene 42: unstable at step \d+: .*stretched"):
        simulate(scene)
    x0 = cloth.initial_positions(scene)
    x0[5, 1] = np.nan
    with pytest.raises(SolverError, match="scene 42: unstable at step 0: non-finite"):
        simulate(scene.replace(max_stretch=3.0), x0=x0)


@pytest.mark.parametrize(
    "changes, name",
    [({"mass": -0.01}, "mass"), ({"spacing": 0.0}, "spacing"), ({"dt": 0.01}, "dt"),
     ({"rows": 2}, "rows"), ({"pin": "left"}, "pin"), ({"k_struct": -1.0}, "k_struct"),
     ({"save_every": 0}, "save_every")],
)
def test_bad_parameters_rejected_before_compute(changes, name):
    with pytest.raises(SceneError, match=name):
        Physics(Scene(**changes))


def test_dt_limit_is_a_real_limit():
    """Just below the stated limit the solver is stable; well above it, it blows up."""
    base = Scene(rows=12, cols=12, pin="none", gravity=(0.0, 0.0, 0.0), damping=0.0,
                 n_steps=3000, save_every=3000, max_stretch=1e6)
    lim = base.dt_limit()
    x0, v0 = random_state(base, 5, pos_noise=0.05, vel=0.05)
    ok = simulate(base.replace(dt=lim), x0, v0)
    assert np.isfinite(ok.x).all() and np.abs(ok.v[-1]).max() < 10
    from factory import solver

    ph = Physics(base)
    P = ph.P.copy()
    P[solver.DT] = 1.6 * lim / 0.9  # beyond 2 / omega_max: the explicit step must diverge
    X, V = solver.to_soa(x0, 12, 12), solver.to_soa(v0, 12, 12)
    O = np.empty((1, 3, 12, 12))
    status, _, _, _ = solver._run(P, X, V, ph.X0, ph.pr, ph.pc, ph.free2d, 3000, 3001, O, O, O)
    assert status != solver.OK or not np.all(np.abs(X) < 1e3)


def test_scene_json_round_trip():
    s = Scene(rows=5, cols=7, wind="constant", wind_velocity=(1.0, 2.0, 3.0), index=3)
    assert Scene.from_json(s.to_json()) == s
    with pytest.raises(SceneError, match="bogus"):
        Scene.from_dict({**s.to_dict(), "bogus": 1})


def test_cloth_starting_below_the_ground_is_refused():
    scene = Scene(rows=8, cols=8, orientation="vertical", ground=True, ground_height=-0.05)
    with pytest.raises(SceneError, match="ground_height"):
        Physics(scene)
