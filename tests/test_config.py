"""Dataset configs: validation names the key; sampling is deterministic, valid and realistic."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swatch.factory import cloth
from swatch.factory.config import ConfigError, DatasetConfig, load_config
from swatch.factory.material import weight_strain_of
from swatch.factory.sampler import sample_scene
from swatch.factory.solver import Physics, simulate

JOBS = Path(__file__).resolve().parents[1] / "jobs"


@pytest.fixture(scope="module")
def train() -> DatasetConfig:
    return load_config(JOBS / "train.toml")


@pytest.mark.parametrize("name", ["tiny", "train", "heldout", "study-train", "study-heldout",
                                  "contact"])
def test_shipped_configs_load_and_round_trip(name):
    cfg = load_config(JOBS / f"{name}.toml")
    assert cfg.name == name
    assert load_config(cfg.to_dict()) == cfg
    assert dict(cfg.split) == {"train": cfg.split.train, "val": cfg.split.val,
                               "test": cfg.split.test}
    assert abs(sum(cfg.split.values()) - 1) < 1e-12


def test_train_config_is_realistic(train):
    assert 100 <= train.n_scenes <= 10_000
    assert train.grid.rows.lo <= 8 and train.grid.rows.hi >= 48
    sizes = {(s.rows, s.cols) for s in (sample_scene(train, train.seed, i) for i in range(64))}
    assert sum(r != c for r, c in sizes) > len(sizes) // 2  # mostly non-square


def test_sampling_is_a_pure_function_of_config_seed_index(train):
    a = [sample_scene(train, 7, i) for i in (5, 0, 3)]
    b = [sample_scene(train, 7, i) for i in (0, 3, 5)]
    assert a[0] == b[2] and a[1] == b[0] and a[2] == b[1]
    assert sample_scene(train, 7, 1) != sample_scene(train, 7, 2)
    assert sample_scene(train, 7, 1) != sample_scene(train, 8, 1)
    # choice order in the file does not matter
    d = train.to_dict()
    d["pin"]["modes"] = dict(reversed(list(d["pin"]["modes"].items())))
    assert sample_scene(load_config(d), 7, 3) == a[2]


def test_changing_one_range_changes_only_that_parameter(train):
    other = train.replace(wind={"speed": [10.0, 12.0]})
    for i in range(20):
        s, t = sample_scene(train, 0, i), sample_scene(other, 0, i)
        assert (s.rows, s.cols, s.spacing, s.mass, s.k_struct, s.pin) == \
               (t.rows, t.cols, t.spacing, t.mass, t.k_struct, t.pin)


def test_sampled_scenes_are_valid_and_inside_the_ranges(train):
    seen_pins, seen_wind, seen_orient = set(), set(), set()
    for i in range(300):
        s = sample_scene(train, train.seed, i)
        s.validate()
        assert s.dt_sub <= s.dt_limit()
        assert 1 <= s.substeps <= train.time.max_substeps
        assert train.grid.rows.lo <= s.rows <= train.grid.rows.hi
        assert train.grid.cols.lo <= s.cols <= train.grid.cols.hi
        assert s.seed == train.seed and s.index == i
        seen_pins.add(s.pin)
        seen_wind.add(s.wind)
        seen_orient.add(s.orientation)
        x0 = cloth.initial_positions(s)
        if s.pin == "none":
            assert s.ground, "an unpinned cloth needs the ground"
        if s.ground:
            assert x0[:, 2].min() > s.ground_height
        if s.sphere:
            d = np.linalg.norm(x0 - np.array(s.sphere_center), axis=1)
            assert d.min() > s.sphere_radius, "a sphere must not start inside the cloth"
            assert s.sphere_center[2] - s.sphere_radius >= s.ground_height - 1e-12 or \
                not s.ground
        if s.pin == "handle":
            assert s.handle_amplitude > 0 and s.handle_frequency > 0
            assert abs(np.linalg.norm(s.handle_axis) - 1) < 1e-12
        # the stiffness gives the drawn weight strain on every scene: never lowered to fit dt
        ws = weight_strain_of(s)
        assert train.material.weight_strain.lo - 1e-12 <= ws <= \
            train.material.weight_strain.hi + 1e-12
        # and the substeps are the fewest that make it stable (with the margin)
        if s.substeps > 1:
            fewer = s.replace(substeps=s.substeps - 1, spring_damping=0.0)
            assert fewer.dt_sub > train.material.stability_margin * fewer.dt_limit()
    assert seen_pins == {"two_corners", "one_corner", "top_edge", "handle", "none"}
    assert seen_wind == {"off", "constant", "gusty"}
    assert seen_orient == {"horizontal", "vertical", "tilted"}


@pytest.mark.parametrize("pin", ["top_edge", "two_corners"])
def test_hanging_cloth_stretches_a_few_percent_as_targeted(pin):
    """Physics check of the stiffness rule: a settled hanging cloth's top springs strain by
    about the drawn target (no strain limit, so the springs alone hold the weight)."""
    cfg = load_config({
        "name": "t", "n_scenes": 4, "grid": {"rows": 10, "cols": 10, "spacing": 0.03},
        "material": {"weight_strain": 0.03, "strain_limit": 0.0, "damping": 4.0,
                     "spring_damping": 0.0},
        "pin": {"modes": [pin]}, "wind": {"modes": ["off"]},
        "orientation": {"modes": ["vertical"], "perturbation": 0.0},
        "sphere": {"probability": 0.0}, "ground": {"probability": 0.0},
        "time": {"n_steps": 3000, "save_every": 3000}})
    s = sample_scene(cfg, 0, 0)
    assert abs(weight_strain_of(s) - 0.03) < 1e-12
    strain = Physics(s).max_stretch(simulate(s).x[-1]) - 1
    assert 0.015 < strain < 0.06, strain


def test_a_large_cloth_from_one_corner_keeps_its_drawn_stiffness_with_substeps():
    """The case the old sampler softened (its k_struct was lowered to the stability cap at
    dt and the strain limit did the work): a 30x30 cloth hanging from one corner. Its drawn
    stiffness is kept and stepped in substeps; the settled corner springs strain about the
    drawn target (the sampler's model is 0.76-1.36x for corners) and the strain limit, left
    on as in the datasets, never acts."""
    cfg = load_config({
        "name": "t", "n_scenes": 1, "grid": {"rows": 30, "cols": 30, "spacing": 0.02},
        "material": {"weight_strain": 0.02, "damping": 8.0, "spring_damping": 0.0,
                     "density": 0.2},
        "pin": {"modes": ["one_corner"]}, "wind": {"modes": ["off"]},
        "orientation": {"modes": ["vertical"], "perturbation": 0.0},
        "sphere": {"probability": 0.0}, "ground": {"probability": 0.0},
        "time": {"n_steps": 1500, "save_every": 1500}})
    s = sample_scene(cfg, 0, 0)
    assert abs(weight_strain_of(s) - 0.02) < 1e-12
    assert s.substeps > 1  # at dt alone this stiffness is beyond the explicit limit
    assert s.replace(substeps=1).dt_sub > s.replace(substeps=1).dt_limit()
    tr = simulate(s)
    strain = tr.max_stretch - 1
    assert 0.01 < strain < 0.04, strain
    assert tr.strain["activity"] == 0.0 and tr.strain["corrected"] == 0


def _err(d: dict) -> str:
    base = {"name": "x", "n_scenes": 2}
    for k, v in d.items():
        if isinstance(v, dict):
            base.setdefault(k, {}).update(v)
        else:
            base[k] = v
    with pytest.raises(ConfigError) as e:
        load_config(base)
    return str(e.value)


@pytest.mark.parametrize("bad, key", [
    ({"colour": 3}, "colour"),
    ({"grid": {"rowz": [8, 9]}}, "grid.rowz"),
    ({"grid": {"rows": "8"}}, "grid.rows"),
    ({"grid": {"rows": [8.5, 9]}}, "grid.rows"),
    ({"grid": {"rows": [14, 8]}}, "grid.rows"),
    ({"grid": {"rows": [2, 8]}}, "grid.rows"),
    ({"grid": {"spacing": 0.0}}, "grid.spacing"),
    ({"grid": {"spacing": [0.01, 0.02, 0.03]}}, "grid.spacing"),
    ({"material": {"weight_strain": [0.0, 0.05]}}, "material.weight_strain"),
    ({"material": {"damping": [0.5, 1e6]}}, "material.damping"),
    ({"material": {"max_stretch": 1.05, "strain_limit": 0.1}}, "material.max_stretch"),
    ({"material": {"k_struct": 500.0, "k_shear": 200.0, "k_bend": 50.0, "mass": 0.01,
                   "weight_strain": 0.02}}, "material.weight_strain"),
    ({"material": {"density": 0.2, "k_struct": 500.0}}, "material.density"),
    ({"material": {"k_struct": 500.0, "k_shear": 200.0, "mass": 0.01}}, "material.k_bend"),
    ({"material": {"k_struct": [0.0, 500.0], "k_shear": 200.0, "k_bend": 50.0,
                   "mass": 0.01}}, "material.k_struct"),
    ({"material": {"k_struct": 500.0, "k_shear": 200.0, "k_bend": 50.0, "mass": 0.0}},
     "material.mass"),
    ({"pin": {"modes": ["two_corners", "three_corners"]}}, "pin.modes"),
    ({"pin": {"modes": {"none": -1}}}, "pin.modes.none"),
    ({"wind": {"modes": {"off": 0}}}, "wind.modes"),
    ({"sphere": {"probability": 1.5}}, "sphere.probability"),
    ({"sphere": 3}, "sphere"),
    ({"split": {"train": 0.9}}, "split"),
    ({"time": {"save_every": 500, "n_steps": 100}}, "time.save_every"),
    ({"time": {"n_steps": True}}, "time.n_steps"),
    ({"n_scenes": 0}, "n_scenes"),
    ({"scenes_per_shard": 1.5}, "scenes_per_shard"),
    ({"name": "a/b"}, "name"),
    ({"time": {"substeps": "fast"}}, "time.substeps"),
    ({"time": {"substeps": 4}}, "time.substeps"),
    ({"time": {"substeps": "auto"}, "convergence": {"target": -1e-3}}, "convergence.target"),
    ({"convergence": {"target": 0.0}}, "convergence.target"),
    ({"convergence": {"target": "1e-3"}}, "convergence.target"),
    ({"convergence": {"check": "yes"}}, "convergence.check"),
    ({"convergence": {"check": 1}}, "convergence.check"),
    ({"convergence": {"max_doublings": 11}}, "convergence.max_doublings"),
    ({"convergence": {"max_doublings": 2.0}}, "convergence.max_doublings"),
    ({"convergence": {"horizon": 50}}, "convergence.horizon"),
    ({"design": {"kind": "sobol"}}, "design.kind"),
    ({"design": {"kind": "lhs", "params": ["colour"]}}, "design.params"),
    ({"design": {"kind": "corners", "params": ["pin"]}, "n_scenes": 2}, "design.params"),
    ({"design": {"kind": "corners", "params": ["density", "damping"]}, "n_scenes": 5},
     "n_scenes"),
    ({"design": {"midpoints": 1}}, "design.midpoints"),
    ({"design": {"shape": "box"}}, "design.shape"),
    ({"collision": {"self": 1}}, "collision.self"),
    ({"collision": {"self": True, "thickness": 0.0}}, "collision.thickness"),
    ({"collision": {"self": True, "thickness": [0.1, 0.8]}}, "collision.thickness"),
    ({"collision": {"friction": -0.2}}, "collision.friction"),
    ({"collision": {"depth": 0.1}}, "collision.depth"),
])
def test_config_errors_name_the_key(bad, key):
    msg = _err(bad)
    assert msg.startswith(f"config: {key}:"), msg


def test_missing_required_key_and_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="n_scenes: required"):
        load_config({"name": "x"})
    p = tmp_path / "c.toml"
    p.write_text('name = "x"\nn_scenes = 2\n[grid]\nrows = [8, 4]\n')
    with pytest.raises(ConfigError, match=r"c\.toml: grid\.rows: empty range"):
        load_config(p)
    p.write_text('name = "x"\nn_scenes = = 2\n')
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")


def test_shard_mapping():
    cfg = load_config({"name": "x", "n_scenes": 7, "scenes_per_shard": 3})
    assert cfg.n_shards == 3
    assert [list(cfg.shard_range(k)) for k in range(3)] == [[0, 1, 2], [3, 4, 5], [6]]
    assert all(cfg.shard_of(i) == i // 3 for i in range(7))


# ---------------------------------------------------------------------------- explicit material
def test_existing_configs_draw_exactly_as_before_the_explicit_material():
    """The explicit material's keys took new slots at the end of the uniform vector: the
    shipped configs' first scenes and their config hash are bit for bit what they were
    (tests/data/first_scenes.json, written before the keys existed)."""
    import json

    from swatch.factory.shards import config_sha256

    before = json.loads((Path(__file__).parent / "data" / "first_scenes.json").read_text())
    for name in ("train", "tiny"):
        # train.toml has since turned self-collision on (which only adds the scenes' fields)
        cfg = load_config(JOBS / f"{name}.toml").replace(
            collision={"self": False, "thickness": 0.2, "friction": 0.3})
        assert config_sha256(cfg) == before[name]["config_sha256"], name
        now = [json.loads(sample_scene(cfg, cfg.seed, i).to_json())
               for i in range(len(before[name]["scenes"]))]
        assert now == before[name]["scenes"], name
        assert not any(k in cfg.to_dict()["material"] for k in ("k_struct", "mass"))


def test_explicit_material_is_the_studys_hand_made_scene():
    """jobs/study-train.toml gives what the study's script built by hand from its uniforms
    (stiffness 500 / 200 / 50 N/m times U(0.7, 1.3), m = 0.01, damping U(0.5, 2), two corners,
    perturbation U(0, 0.3), dt 1 ms, one substep): for scene i, from the uniforms of its slots."""
    import dataclasses
    import math

    from swatch.factory.sampler import _SLOT, N_SLOTS
    from swatch.factory.scene import Scene

    cfg = load_config(JOBS / "study-train.toml")
    assert cfg.material.explicit and cfg.material.weight_strain is None
    for i in range(cfg.n_scenes):
        u = np.random.default_rng([cfg.seed, i]).random(N_SLOTS)
        s = sample_scene(cfg, cfg.seed, i)
        assert 8 <= s.rows <= 14 and 8 <= s.cols <= 14
        hand = Scene(rows=s.rows, cols=s.cols, spacing=0.025, mass=0.01,
                     k_struct=500.0 * (0.7 + 0.6 * u[_SLOT["k_struct"]]),
                     k_shear=200.0 * (0.7 + 0.6 * u[_SLOT["k_shear"]]),
                     k_bend=50.0 * (0.7 + 0.6 * u[_SLOT["k_bend"]]),
                     damping=0.5 + 1.5 * u[_SLOT["damping"]], pin="two_corners",
                     perturbation=0.3 * u[_SLOT["perturbation"]], n_steps=1000,
                     save_every=10, seed=cfg.seed, index=i)
        for f in dataclasses.fields(Scene):
            a, b = getattr(s, f.name), getattr(hand, f.name)
            if isinstance(b, float):
                assert math.isclose(a, b, rel_tol=1e-13, abs_tol=1e-15), (i, f.name, a, b)
            else:
                assert a == b, (i, f.name, a, b)
    held = load_config(JOBS / "study-heldout.toml")
    sizes = {(s.rows, s.cols) for s in (sample_scene(held, held.seed, i)
                                        for i in range(held.n_scenes))}
    assert all(15 <= r <= 19 and 15 <= c <= 19 for r, c in sizes)  # none trained on


def test_explicit_stiffness_is_never_lowered_and_round_trips():
    """A stiff explicit material keeps its stiffness and gets the substeps it needs; one
    beyond time.max_substeps is refused naming the keys to change."""
    d = {"name": "stiff", "n_scenes": 2,
         "material": {"k_struct": 20000.0, "k_shear": [2000.0, 4000.0], "k_bend": 200.0,
                      "mass": [0.002, 0.004]}}
    cfg = load_config(d)
    assert load_config(cfg.to_dict()) == cfg
    assert "density" not in cfg.to_dict()["material"]
    s = sample_scene(cfg, 0, 1)
    assert s.k_struct == 20000.0 and 2000.0 <= s.k_shear <= 4000.0 and s.k_bend == 200.0
    assert 0.002 <= s.mass <= 0.004
    assert s.substeps > 1 and s.dt_sub <= s.dt_limit()
    assert s.replace(substeps=s.substeps - 1).dt_sub > \
        cfg.material.stability_margin * s.replace(substeps=s.substeps - 1).dt_limit()
    with pytest.raises(ConfigError, match=r"time\.max_substeps: .*k_struct 20000.*material\."
                                          r"k_struct / k_shear / k_bend's upper bound"):
        load_config({**d, "time": {"max_substeps": 2}})
    assert all(sample_scene(load_config(JOBS / "study-train.toml"), 1, i).substeps == 1
               for i in range(8))  # the study's soft cloth: one substep per dt
