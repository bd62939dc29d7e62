"""Sampling designs (`[design]` of a dataset config): how a dataset's scenes cover the box of
its parameter ranges.

Every scene parameter reads its own fixed slot of a vector of uniforms (`SLOTS`,
`swatch.factory.sampler`), drawn from `default_rng([seed, i])` for scene `i`. A design only
replaces some of those uniforms before the sampler maps them through the config's ranges:

- `random` (the default) replaces nothing: scenes are drawn as they always were, bit for bit.
- `lhs`: a Latin hypercube over the dataset's n scenes. For each design slot its column is
  `(perm[i] + jitter[i]) / n`, perm a permutation and jitter in [0, 1) from a generator seeded
  by (seed, slot), so every parameter has exactly one scene in each of its n strata.
- `corners`: the 2^d corners of the box of d named ranges (u = 0 and 1: the range's ends),
  optionally followed by its d 2^(d-1) edge midpoints (one coordinate at u = 0.5).
- `corners_every = k` with `random` or `lhs`: every k-th scene (index % k == 0) is put on a
  corner of the named ranges instead, the 2^d corners in turn, its other slots as drawn: a
  training set that visits the box's corners (a random draw of 1,200 scenes puts on average
  0.4 scenes in a given corner's region of five parameters, each in the fifth of its range
  nearest the corner).

A design is a pure function of (config, seed, n_scenes): never of the ranks, their count or
the order of work. Slots outside the design keep their per-scene uniforms. The config (and
its checks, `problem`) imports this module; this module reads the config only by attribute.
"""

from __future__ import annotations

import functools
import itertools
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from swatch.factory.config import DatasetConfig

#: each scene parameter reads its own uniform, so a config change touches only that parameter
SLOTS = ("rows", "cols", "spacing", "density", "weight_strain", "shear_ratio", "bend_ratio",
         "spring_damping", "damping", "friction", "pin", "handle_amplitude",
         "handle_frequency", "handle_theta", "handle_phi", "wind", "wind_speed", "wind_azimuth",
         "wind_elevation", "wind_drag", "gust_amplitude", "gust_frequency", "orientation",
         "tilt", "perturbation", "sphere", "sphere_radius", "sphere_overlap", "sphere_offset",
         "sphere_depth", "sphere_side", "ground", "ground_height", "ground_drop", "n_steps",
         "save_every", "k_struct", "k_shear", "k_bend", "mass", "thickness",
         "self_friction")  # new slots go at the end
SLOT = {n: i for i, n in enumerate(SLOTS)}
N_SLOTS = 64  # room for future parameters without changing existing draws

KINDS = ("random", "lhs", "corners")
#: the most scenes a `corners` design may ask for (2^12 corners)
MAX_POINTS = 4096
#: mixed into the design generator's seed: never the stream of a scene (`[seed, i]`)
_LHS_TAG = 0x4C4853

_MATERIAL = ("density", "weight_strain", "shear_ratio", "bend_ratio", "spring_damping",
             "damping", "friction", "k_struct", "k_shear", "k_bend", "mass")
#: slot -> the config range it is mapped through (u = 0 and 1 are that range's ends)
RANGES = {"rows": "grid.rows", "cols": "grid.cols", "spacing": "grid.spacing",
          **{k: f"material.{k}" for k in _MATERIAL},
          "handle_amplitude": "pin.handle_amplitude", "handle_frequency": "pin.handle_frequency",
          "wind_speed": "wind.speed", "wind_elevation": "wind.elevation",
          "wind_drag": "wind.drag", "gust_amplitude": "wind.gust_amplitude",
          "gust_frequency": "wind.gust_frequency", "tilt": "orientation.tilt",
          "perturbation": "orientation.perturbation", "sphere_radius": "sphere.radius",
          "sphere_overlap": "sphere.overlap", "sphere_offset": "sphere.offset",
          "sphere_depth": "sphere.depth", "ground_height": "ground.height",
          "ground_drop": "ground.drop", "n_steps": "time.n_steps",
          "save_every": "time.save_every", "thickness": "collision.thickness",
          "self_friction": "collision.friction"}
#: categorical slots: a weighted choice, or a yes/no with a probability (None: even odds)
CHOICES = {"pin": "pin.modes", "wind": "wind.modes", "orientation": "orientation.modes"}
COINS = {"sphere": "sphere.probability", "ground": "ground.probability", "sphere_side": None}
#: directions drawn uniformly, with no key in the config (azimuths wrap: u = 0 is u = 1)
DIRECTIONS = ("handle_theta", "handle_phi", "wind_azimuth")
assert sorted([*RANGES, *CHOICES, *COINS, *DIRECTIONS]) == sorted(SLOTS)


def _get(config: DatasetConfig, dotted: str) -> Any:
    sec, key = dotted.split(".")
    return getattr(getattr(config, sec), key)


def varies(config: DatasetConfig, slot: str) -> bool:
    """Whether this config draws the slot at all (a fixed value `lo == hi`, an unused range
    (None), a single choice or a certain coin is not drawn: there is nothing to design)."""
    if slot in RANGES:
        r = _get(config, RANGES[slot])
        return r is not None and r.lo < r.hi
    if slot in CHOICES:
        return sum(w > 0 for _, w in _get(config, CHOICES[slot]).options) > 1
    if slot in COINS:
        return COINS[slot] is None or 0.0 < _get(config, COINS[slot]) < 1.0
    return True


def drawn(config: DatasetConfig) -> tuple[str, ...]:
    """Every slot the config draws, in slot order: `lhs`'s parameters when none are named."""
    return tuple(s for s in SLOTS if varies(config, s))


def params(config: DatasetConfig) -> tuple[str, ...]:
    """The design's parameters (empty for `random` without `corners_every`)."""
    d = config.design
    if d.kind == "random":
        return d.params if d.corners_every else ()
    return d.params or drawn(config)


def corner_of(config: DatasetConfig, index: int) -> int | None:
    """Which corner (in `itertools.product` order over `design.params`) scene `index` of a
    random or lhs set with `corners_every = k` sits on: every k-th scene, the corners in
    turn; None for the other scenes and for every other design."""
    d = config.design
    k = d.corners_every
    if not k or d.kind == "corners" or index % k:
        return None
    return (index // k) % (2 ** len(d.params))


def size(d: int, midpoints: bool) -> int:
    """Points of a `corners` design over d ranges: 2^d corners (+ d 2^(d-1) edge midpoints)."""
    return 2 ** d + (d * 2 ** (d - 1) if midpoints else 0)


def _source(slot: str) -> str:
    for table in (RANGES, CHOICES, COINS):
        if slot in table:
            return table[slot] or "even odds"
    return "a uniform direction"


def _slot_problem(config: DatasetConfig, slot: str, corners: bool) -> str | None:
    if corners and (slot in CHOICES or slot in COINS):
        return (f"design.params: {slot!r} is categorical ({_source(slot)}): a box has no "
                f"corner in it; fix it in the config (one option, or probability 0 or 1) or "
                f"use kind = \"lhs\"")
    if corners and slot in DIRECTIONS:
        return (f"design.params: {slot!r} is a direction drawn uniformly (no range in the "
                f"config): it has no corners; use kind = \"lhs\"")
    if not varies(config, slot):
        src = _source(slot)
        value = _get(config, src) if "." in src else None
        shown = value.to_value() if hasattr(value, "to_value") else value
        how = "is unused" if shown is None else f"= {shown!r}"
        return (f"design.params: {slot!r} is not drawn by this config ({src} {how}): there "
                f"is nothing to design over")
    return None


def problem(config: DatasetConfig) -> str | None:
    """The config's design error as one line starting with its key, or None (the config's
    cross-key checks raise it)."""
    d = config.design
    if d.kind != "corners" and d.midpoints:
        return "design.midpoints: only with kind = \"corners\""
    if d.corners_every:
        if d.kind == "corners":
            return "design.corners_every: only with kind = \"random\" or \"lhs\""
        if not d.params:
            return ("design.corners_every: needs the ranges whose corners to visit "
                    "(design.params, e.g. [\"density\", \"damping\"])")
        if d.corners_every < 2:
            return ("design.corners_every: 1 would put every scene on a corner; use "
                    "kind = \"corners\"")
        for slot in d.params:
            if (msg := _slot_problem(config, slot, True)) is not None:
                return msg
        if 2 ** len(d.params) > MAX_POINTS:
            return (f"design.params: {len(d.params)} ranges give {2 ** len(d.params)} "
                    f"corners, more than {MAX_POINTS}: name fewer")
    if d.kind == "random":
        if d.params and not d.corners_every:
            return "design.params: only with kind = \"lhs\" or \"corners\" (or corners_every)"
        return None
    dup = [p for i, p in enumerate(d.params) if p in d.params[:i]]
    if dup:
        return f"design.params: {dup[0]!r} named twice"
    corners = d.kind == "corners"
    if corners and not d.params:
        return ("design.params: kind = \"corners\" needs the ranges whose corners to take "
                "(e.g. params = [\"density\", \"damping\"])")
    for slot in d.params:
        if (msg := _slot_problem(config, slot, corners)) is not None:
            return msg
    return _size_problem(config) if corners else None


def _size_problem(config: DatasetConfig) -> str | None:
    """A corners design too large, or not the size n_scenes says."""
    d = config.design
    n, dim = size(len(d.params), d.midpoints), len(d.params)
    if n > MAX_POINTS:
        return (f"design.params: {dim} ranges give {n} corners"
                f"{' and edge midpoints' if d.midpoints else ''}, more than {MAX_POINTS}: "
                f"name fewer")
    if config.n_scenes != n:
        what = f"{2 ** dim} corners" + (f" + {n - 2 ** dim} edge midpoints" if d.midpoints
                                        else "")
        return (f"n_scenes: {config.n_scenes}, but design.kind = \"corners\" over {dim} "
                f"ranges has {n} points ({what}); set n_scenes = {n}")
    return None


@functools.lru_cache(maxsize=16)
def _corner_points(dim: int, midpoints: bool) -> np.ndarray:
    """(size, dim) unit coordinates: the corners in `itertools.product` order (the first
    parameter slowest), then per axis the midpoints of the edges along it."""
    corners = list(itertools.product((0.0, 1.0), repeat=dim))
    mids = [c[:k] + (0.5,) + c[k:] for k in range(dim) if midpoints
            for c in itertools.product((0.0, 1.0), repeat=dim - 1)]
    out = np.array(corners + mids, dtype=float).reshape(-1, dim)
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=8)
def _lhs(seed: int, n: int, slots: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(strata, u), each (n, len(slots)): column k from its own generator seeded by (seed,
    slot), so adding a parameter to the design leaves the others' columns as they were."""
    strata = np.empty((n, len(slots)), dtype=np.int64)
    u = np.empty((n, len(slots)))
    for k, slot in enumerate(slots):
        rng = np.random.default_rng([seed, SLOT[slot], _LHS_TAG])
        strata[:, k] = rng.permutation(n)
        u[:, k] = np.minimum((strata[:, k] + rng.random(n)) / n, np.nextafter(1.0, 0.0))
    strata.flags.writeable = u.flags.writeable = False
    return strata, u


def unit_points(config: DatasetConfig, seed: int) -> np.ndarray:
    """The design's (n_scenes, d) uniforms, column k for `params(config)[k]` (random: (n, 0))."""
    d, names = config.design, params(config)
    if d.kind == "corners":
        return _corner_points(len(names), d.midpoints)
    if d.kind == "lhs":
        return _lhs(seed, config.n_scenes, names)[1]
    return np.empty((config.n_scenes, 0))


def _check_index(config: DatasetConfig, index: int) -> None:
    if index >= config.n_scenes:
        raise ValueError(f"scene {index} is beyond the {config.design.kind} design of "
                         f"n_scenes = {config.n_scenes} points")


def place(config: DatasetConfig, seed: int, index: int, u: np.ndarray) -> None:
    """Overwrite scene `index`'s design slots of its uniforms `u` (in place; random: none)."""
    names = params(config)
    if not names:
        return
    _check_index(config, index)
    c = corner_of(config, index)
    if c is not None:
        row = _corner_points(len(names), False)[c]
    elif config.design.kind == "random":
        return
    else:
        row = unit_points(config, seed)[index]
    for k, slot in enumerate(names):
        u[SLOT[slot]] = row[k]


def point(config: DatasetConfig, seed: int, index: int) -> dict:
    """Which design point scene `index` is: its corner's unit coordinates (0: the range's
    low end, 1: its high end, 0.5: an edge midpoint) or its stratum (0..n-1) per parameter."""
    _check_index(config, index)
    names = params(config)
    c = corner_of(config, index)
    if config.design.kind == "corners" or c is not None:
        row = (unit_points(config, seed)[index] if c is None
               else _corner_points(len(names), False)[c])
        return {"index": index, "u": {p: float(row[k]) for k, p in enumerate(names)}}
    if config.design.kind == "random":
        return {"index": index}
    row = _lhs(seed, config.n_scenes, names)[0][index]
    return {"index": index, "stratum": {p: int(row[k]) for k, p in enumerate(names)}}


def record(config: DatasetConfig) -> dict | None:
    """dataset.json's `design` (None for random: such a dataset.json is as it always was)."""
    d = config.design
    if d.kind == "random" and not d.corners_every:
        return None
    out = {"kind": d.kind, "params": list(params(config)), "midpoints": d.midpoints,
           "n": config.n_scenes}
    if d.corners_every:
        out["corners_every"] = d.corners_every
    return out | {"points": [point(config, config.seed, i) for i in range(config.n_scenes)]}
