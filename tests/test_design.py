"""Sampling designs (`[design]`, `swatch.factory.design`): random is today's draw bit for bit,
corners are exactly the box's corners (and edge midpoints), lhs puts one scene in each of the
n strata of every parameter, and a design never depends on the order of work or the ranks."""

from __future__ import annotations

import hashlib
import itertools
import json
import random
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest
from mpirun import run_swatch

from swatch.factory import design
from swatch.factory.config import ConfigError, Range, load_config
from swatch.factory.configtoml import dumps
from swatch.factory.generate import sample_all
from swatch.factory.sampler import sample_scene
from swatch.factory.shards import config_sha256, dataset_meta

ROOT = Path(__file__).resolve().parents[1]
JOBS = ROOT / "jobs"
#: written before `[design]` existed: per shipped dataset config, its hash and a sha256 of its
#: first (up to 64) scenes' JSON
BEFORE = json.loads((ROOT / "tests" / "data" / "design_random_before.json").read_text())


def _scenes_sha(cfg, n: int) -> str:
    text = "\n".join(sample_scene(cfg, cfg.seed, i).to_json() for i in range(n))
    return hashlib.sha256(text.encode()).hexdigest()


@pytest.fixture(scope="module")
def heldout():
    return load_config(JOBS / "heldout.toml")


def _corners(cfg, params, midpoints=False):
    n = design.size(len(params), midpoints)
    return cfg.replace(n_scenes=n, design={"kind": "corners", "params": params,
                                           "midpoints": midpoints})


# ---------------------------------------------------------------------------- random
@pytest.mark.parametrize("name", sorted(BEFORE))
def test_random_is_todays_draw_bit_for_bit(name):
    cfg = load_config(JOBS / f"{name}.toml")
    want = BEFORE[name]
    assert config_sha256(cfg) == want["config_sha256"]
    assert _scenes_sha(cfg, want["n"]) == want["scenes_sha256"]
    if cfg.design.kind != "random" or cfg.design.corners_every:  # a shipped design (a
        rec = design.record(cfg)  # corners set, training that visits the corners): pinned
        assert rec["n"] == cfg.n_scenes
        if cfg.design.corners_every:  # ... and off its corners, the random draw exactly
            plain = cfg.replace(design={"kind": "random", "params": [], "corners_every": 0})
            k = cfg.design.corners_every
            for i in (1, 2, k - 1, k + 1):
                assert sample_scene(cfg, cfg.seed, i) == sample_scene(plain, plain.seed, i)
            assert sample_scene(cfg, cfg.seed, k) != sample_scene(plain, plain.seed, k)
        return
    said = cfg.replace(design={"kind": "random"})  # written out: the same config
    assert said == cfg and config_sha256(said) == want["config_sha256"]
    assert design.record(cfg) is None and "design" not in cfg.identity()


def test_every_shipped_dataset_config_is_pinned():
    shipped = set()
    for p in JOBS.glob("*.toml"):
        try:
            shipped.add(load_config(p).name)
        except ConfigError:  # an experiment or training config, not a dataset
            continue
    assert shipped <= set(BEFORE), shipped - set(BEFORE)


# ---------------------------------------------------------------------------- corners
def test_corners_are_exactly_the_range_ends_in_every_combination(heldout):
    cfg = _corners(heldout, ["damping", "friction"])
    m = cfg.material
    got = [(s.damping, s.friction) for s in sample_all(cfg)]
    ends = list(itertools.product((m.damping.lo, m.damping.hi), (m.friction.lo, m.friction.hi)))
    assert got == ends  # exact: u = 1 is the range's high end, not one rounding below it
    # every other parameter is the random draw's, slot for slot
    rand = [sample_scene(heldout, heldout.seed, i) for i in range(4)]
    assert [(s.rows, s.cols, s.spacing, s.pin, s.wind) for s in sample_all(cfg)] == \
           [(s.rows, s.cols, s.spacing, s.pin, s.wind) for s in rand]
    assert [design.point(cfg, cfg.seed, i)["u"] for i in range(4)] == \
           [{"damping": a, "friction": b} for a, b in itertools.product((0.0, 1.0), repeat=2)]


def test_corners_of_integer_ranges_and_derived_mass(heldout):
    cfg = _corners(heldout, ["rows", "density"])
    g, m = cfg.grid, cfg.material
    ends = list(itertools.product((g.rows.lo, g.rows.hi), (m.density.lo, m.density.hi)))
    assert (g.rows.lo, g.rows.hi) == (12, 56)
    for s, (rows, density) in zip(sample_all(cfg), ends, strict=True):
        assert s.rows == rows and s.mass == density * s.spacing * s.spacing  # as the sampler


def test_corners_with_midpoints_add_the_edge_midpoints(heldout):
    cfg = _corners(heldout, ["damping", "friction"], midpoints=True)
    assert cfg.n_scenes == 8
    d, f = cfg.material.damping, cfg.material.friction
    dm, fm = d.draw(0.5), f.draw(0.5)
    got = [(s.damping, s.friction) for s in sample_all(cfg)]
    assert got[:4] == list(itertools.product((d.lo, d.hi), (f.lo, f.hi)))
    assert sorted(got[4:]) == sorted([(dm, f.lo), (dm, f.hi), (d.lo, fm), (d.hi, fm)])
    assert (dm, fm) == pytest.approx((0.6, 0.25), abs=1e-15)  # the middle, to rounding


def test_a_unit_of_one_is_exactly_the_high_end():
    for r in (Range(0.03, 0.29), Range(0.3, 2.0), Range(-0.25, 0.25), Range(8, 15, True)):
        # 0.03 + (0.29 - 0.03) is 0.29000000000000004: the end must not be one rounding off
        assert r.draw(1.0) == r.hi and r.draw(0.0) == r.lo
        assert r.draw(np.nextafter(1.0, 0.0)) <= r.hi


def test_corners_every_visits_each_corner_in_turn_and_leaves_the_rest_random(heldout):
    """Every 4th scene of a random set on a corner of (density, damping), the four corners in
    turn; every other scene, and every other slot of a corner scene, is the random draw."""
    cfg = heldout.replace(design={"kind": "random", "params": ["density", "damping"],
                                  "corners_every": 4})
    assert load_config(cfg.to_dict()) == cfg and config_sha256(cfg) != config_sha256(heldout)
    rand, got = sample_all(heldout), sample_all(cfg)
    m = cfg.material
    ends = list(itertools.product((m.density.lo, m.density.hi), (m.damping.lo, m.damping.hi)))
    for i, (a, b) in enumerate(zip(rand, got, strict=True)):
        if i % 4:
            assert a == b
            assert design.point(cfg, cfg.seed, i) == {"index": i}
            continue
        dens, damp = ends[(i // 4) % 4]
        assert (b.mass, b.damping) == (dens * b.spacing * b.spacing, damp)
        assert b.replace(mass=a.mass, damping=a.damping, k_struct=a.k_struct,
                         k_shear=a.k_shear, k_bend=a.k_bend, spring_damping=a.spring_damping,
                         substeps=a.substeps) == a
    rec = design.record(cfg)
    assert rec["corners_every"] == 4 and len(rec["points"]) == cfg.n_scenes
    assert rec["points"][8] == {"index": 8, "u": {"density": 1.0, "damping": 0.0}}
    # lhs keeps its strata on the other scenes
    lhs = heldout.replace(design={"kind": "lhs", "params": ["density", "damping"]})
    mix = lhs.replace(design={"kind": "lhs", "params": ["density", "damping"],
                              "corners_every": 4})
    assert [s for i, s in enumerate(sample_all(mix)) if i % 4] == \
           [s for i, s in enumerate(sample_all(lhs)) if i % 4]


# ---------------------------------------------------------------------------- lhs
def _stratum(r: Range, v: float, n: int) -> int:
    return int(np.floor((v - r.lo) / (r.hi - r.lo) * n))


def test_lhs_puts_one_scene_in_each_stratum_of_every_parameter(heldout):
    n = 16
    cfg = heldout.replace(n_scenes=n, design={"kind": "lhs"})
    names = design.params(cfg)
    assert names == design.drawn(heldout) and "n_steps" not in names  # fixed: not drawn
    assert {"density", "damping", "wind_speed", "pin", "wind"} <= set(names)
    u = design.unit_points(cfg, cfg.seed)
    assert u.shape == (n, len(names)) and ((0 <= u) & (u < 1)).all()
    for k in range(len(names)):
        assert sorted(np.floor(u[:, k] * n).astype(int)) == list(range(n)), names[k]
    strata = [design.point(cfg, cfg.seed, i)["stratum"] for i in range(n)]
    assert all(sorted(p[q] for p in strata) == list(range(n)) for q in names)
    # and in the scenes themselves: one damping, friction and spacing per stratum
    scenes = sample_all(cfg)
    m = cfg.material
    for r, vals in ((m.damping, [s.damping for s in scenes]),
                    (m.friction, [s.friction for s in scenes]),
                    (cfg.grid.spacing, [s.spacing for s in scenes])):
        assert sorted(_stratum(r, v, n) for v in vals) == list(range(n))
    # a random draw of 16 leaves strata empty (the reason for the design)
    rand = [sample_scene(heldout, heldout.seed, i).damping for i in range(n)]
    assert len({_stratum(m.damping, v, n) for v in rand}) < n


def test_lhs_over_named_params_leaves_the_others_random(heldout):
    cfg = heldout.replace(n_scenes=8, design={"kind": "lhs", "params": ["damping"]})
    rand = [sample_scene(heldout, heldout.seed, i) for i in range(8)]
    for s, r in zip(sample_all(cfg), rand, strict=True):
        assert (s.rows, s.cols, s.spacing, s.mass, s.pin, s.friction) == \
               (r.rows, r.cols, r.spacing, r.mass, r.pin, r.friction)
    # a parameter's column does not depend on which others share the design
    two = cfg.replace(design={"params": ["friction", "damping"]})
    assert [s.damping for s in sample_all(two)] == [s.damping for s in sample_all(cfg)]


# ---------------------------------------------------------------------------- purity, records
def test_a_design_is_a_pure_function_of_config_seed_index_and_n(heldout):
    cfg = heldout.replace(n_scenes=12, scenes_per_shard=4, design={"kind": "lhs"})
    want = sample_all(cfg)
    order = list(range(12))
    random.Random(3).shuffle(order)
    design._lhs.cache_clear()  # nothing carried over from another draw
    assert {i: sample_scene(cfg, cfg.seed, i) for i in order} == dict(enumerate(want))
    assert sample_all(cfg.replace(n_scenes=13))[:12] != want  # n is part of the design
    assert sample_all(cfg.replace(seed=cfg.seed + 1)) != want
    with pytest.raises(ValueError, match="beyond the lhs design of n_scenes = 12"):
        sample_scene(cfg, cfg.seed, 12)
    # dataset.json's record does not depend on the order the shards came back in
    recs = [{"shard": k, "name": f"shard-{k:05d}.h5", "first": 4 * k, "stop": 4 * k + 4,
             "sha256": "0", "size": 1, "scenes": list(range(4 * k, 4 * k + 4)),
             "rejected": []} for k in range(3)]
    a, b = dataset_meta(cfg, recs), dataset_meta(cfg, recs[::-1])
    assert json.dumps(a) == json.dumps(b)
    assert a["design"]["kind"] == "lhs" and a["design"]["n"] == 12
    assert [p["index"] for p in a["design"]["points"]] == list(range(12))
    assert "design" not in dataset_meta(heldout.replace(n_scenes=12, scenes_per_shard=4), recs)


def test_design_round_trips_and_changes_the_hash(heldout):
    cfg = _corners(heldout, ["density", "wind_speed"], midpoints=True)
    assert load_config(cfg.to_dict()) == cfg
    assert load_config(tomllib.loads(dumps(cfg.to_dict()))) == cfg
    assert cfg.identity()["design"] == {"kind": "corners", "params": ["density", "wind_speed"],
                                        "midpoints": True}
    assert config_sha256(cfg) != config_sha256(heldout.replace(n_scenes=8))


@pytest.mark.parametrize("bad, key, words", [
    ({"design": {"kind": "sobol"}}, "design.kind", "'random', 'lhs', 'corners'"),
    ({"design": {"kind": "lhs", "params": ["colour"]}}, "design.params", "valid: rows, cols"),
    ({"design": {"kind": "lhs", "params": "density"}}, "design.params", "list of names"),
    ({"design": {"kind": "corners", "params": ["density", "pin"]}, "n_scenes": 4},
     "design.params", "'pin' is categorical"),
    ({"design": {"kind": "corners", "params": ["sphere"]}, "n_scenes": 2},
     "design.params", "'sphere' is categorical"),
    ({"design": {"kind": "corners", "params": ["wind_azimuth"]}, "n_scenes": 2},
     "design.params", "direction"),
    ({"design": {"kind": "corners", "params": ["mass"]}, "n_scenes": 2},
     "design.params", "material.mass is unused"),
    ({"design": {"kind": "lhs", "params": ["n_steps"]}}, "design.params", "time.n_steps = 2000"),
    ({"design": {"kind": "corners", "params": ["density", "density"]}, "n_scenes": 4},
     "design.params", "named twice"),
    ({"design": {"kind": "corners"}}, "design.params", "needs the ranges"),
    ({"design": {"kind": "corners", "params": ["density", "damping"]}}, "n_scenes",
     "has 4 points (4 corners); set n_scenes = 4"),
    ({"design": {"kind": "corners", "params": ["density", "damping"], "midpoints": True},
      "n_scenes": 4}, "n_scenes", "8 points (4 corners + 4 edge midpoints)"),
    ({"design": {"kind": "corners",
                 "params": ["rows", "cols", "spacing", "density", "weight_strain",
                            "shear_ratio", "bend_ratio", "spring_damping", "damping",
                            "friction", "handle_amplitude", "handle_frequency",
                            "wind_speed"]}, "n_scenes": 8192}, "design.params",
     "13 ranges give 8192 corners, more than 4096"),
    ({"design": {"midpoints": True}}, "design.midpoints", "only with kind = \"corners\""),
    ({"design": {"params": ["density"]}}, "design.params", "only with kind = \"lhs\""),
    ({"design": {"corners_every": 8}}, "design.corners_every", "needs the ranges"),
    ({"design": {"corners_every": 1, "params": ["density"]}}, "design.corners_every",
     "use kind = \"corners\""),
    ({"design": {"kind": "corners", "params": ["density"], "corners_every": 4},
      "n_scenes": 2}, "design.corners_every", "only with kind = \"random\" or \"lhs\""),
    ({"design": {"corners_every": 4, "params": ["pin"]}}, "design.params", "categorical"),
])
def test_design_errors_are_one_line_naming_the_key(heldout, bad, key, words):
    d = heldout.to_dict()
    for k, v in bad.items():
        d[k] = {**d[k], **v} if isinstance(v, dict) else v
    with pytest.raises(ConfigError) as e:
        load_config(d)
    msg = str(e.value)
    assert msg.startswith(f"config: {key}:") and words in msg and "\n" not in msg, msg


# ---------------------------------------------------------------------------- generate
def _design_toml(tmp: Path) -> Path:
    """tiny.toml as 4 short corners scenes (no truth check): seconds per run."""
    text = (JOBS / "tiny.toml").read_text()
    text = text.replace("n_scenes = 8", "n_scenes = 4").replace("n_steps = 400", "n_steps = 40")
    p = tmp / "corners.toml"
    p.write_text(text + '\n[convergence]\ncheck = false\n'
                 '\n[design]\nkind = "corners"\nparams = ["damping", "friction"]\n')
    cfg = load_config(p)
    assert cfg.n_scenes == 4 and cfg.time.n_steps.hi == 40, "tiny.toml changed"
    return p


def test_generate_records_the_design_alike_on_1_and_2_ranks_and_resumes(tmp_path):
    from mpi4py import MPI

    from swatch.factory.generate import generate

    cfg_path = _design_toml(tmp_path)
    one, two = tmp_path / "one", tmp_path / "two"
    run_swatch(0, "generate", str(cfg_path), "--out", str(one), "--no-progress", timeout=120)
    run_swatch(2, "generate", str(cfg_path), "--out", str(two), "--no-progress", timeout=120)
    meta = (one / "dataset.json").read_bytes()
    assert (two / "dataset.json").read_bytes() == meta
    assert [(one / f"shard-0000{k}.h5").read_bytes() == (two / f"shard-0000{k}.h5").read_bytes()
            for k in range(2)] == [True, True]
    rec = json.loads(meta)["design"]
    assert rec["kind"] == "corners" and rec["params"] == ["damping", "friction"]
    assert rec["n"] == 4 and rec["midpoints"] is False
    assert [p["u"] for p in rec["points"]] == [{"damping": a, "friction": b} for a, b in
                                              itertools.product((0.0, 1.0), repeat=2)]
    with h5py.File(one / "shard-00001.h5", "r") as f:  # and each scene's own record
        assert json.loads(f["scenes/000003"].attrs["design_point"]) == rec["points"][3]
    # a rerun of the same config finds every shard done and writes the same record
    res = generate(load_config(cfg_path), one, MPI.COMM_SELF, progress=False)
    assert (res.built, res.skipped) == (0, 2)
    assert (one / "dataset.json").read_bytes() == meta
