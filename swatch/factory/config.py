"""Dataset configs: ranges and choices for every scene parameter (the sampler that draws
scenes from them is `swatch.factory.sampler`, their material `swatch.factory.material`).

A config is a TOML file (see `jobs/tiny.toml`) loaded into the frozen `DatasetConfig`. Every
key is checked against a schema: unknown keys, wrong types and impossible ranges are refused
with the key's dotted name (`grid.rows: ...`). A value that is a range may be written as a
scalar (fixed) or `[lo, hi]` (uniform, integers inclusive); a choice is a list of names
(uniform) or a table `{name = weight}`.

Scene `i` is `sample_scene(config, seed, i)`, drawn from `numpy.random.default_rng([seed, i])`.
Each parameter reads its own fixed slot of one vector of uniforms, so a scene depends only on
(config, seed, i), and narrowing one range in a config changes only that parameter.

Realistic material (DESIGN, "Physics"): real cloth stretches a few percent under its own weight.
The sampler draws a target weight strain and derives `k_struct` from the weight the top springs
carry for the scene's size, pin pattern, mass and spacing (`top_spring_load`); shear and bending
stiffness are ratios of `k_struct`. That stiffness is never lowered to fit the time step: the
scene is stepped in `substeps` substeps of `dt`, the fewest that put the material inside the
explicit integrator's stability condition (omega^2 dt^2 + 2 gamma dt < 4) with
`stability_margin` to spare (`material_of`). The Provot strain limit (`material.strain_limit`)
is only a safety net. Every sampled scene passes `Scene.validate()` by construction.

Explicit material (the published study's soft cloth): `material.k_struct`, `k_shear`, `k_bend`
(N/m) and `mass` (kg per vertex), all four, give the stiffness and mass themselves instead of
`weight_strain`, `density`, `shear_ratio` and `bend_ratio` (a config giving keys of both is
refused by key). The substeps rule is the same: the stiffness is never lowered.

Accuracy (`[convergence]`, `swatch.factory.convergence`): each scene's truth is compared with
itself at twice the substeps, and `time.substeps = "auto"` doubles the substeps until they
differ by at most `convergence.target`. Keys added after datasets existed (`LATE_KEYS`) are
left out of `DatasetConfig.identity` at their defaults, so older configs hash as they did.

Sampling design (`[design]`, `swatch.factory.design`): `random` (the default, as above),
`lhs` (a Latin hypercube over the n scenes) or `corners` (the box's corners of named ranges).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from swatch.factory import design as design_
from swatch.factory.material import G, substeps_for, worst_substeps  # noqa: F401
from swatch.factory.scene import (
    ORIENTATIONS,
    PIN_MODES,
    WIND_MODES,
)

#: how a scene's substeps are chosen (`time.substeps`)
SUBSTEP_RULES = ("stable", "auto")

#: 2: scenes carry `substeps`; Coulomb friction; the strain limit converges and is recorded
FORMAT_VERSION = 2


class ConfigError(ValueError):
    """A dataset config is invalid; the message starts with the offending key."""


# ---------------------------------------------------------------------------- value types
@dataclass(frozen=True)
class Range:
    """A closed interval `[lo, hi]`; `lo == hi` is a fixed value."""

    lo: float
    hi: float
    integer: bool = False

    def draw(self, u: float) -> float | int:
        """Map a uniform u in [0, 1) into the range (integers: inclusive, equal odds); u = 1
        (a design's corner) is exactly `hi`."""
        if u >= 1.0:
            return int(self.hi) if self.integer else float(self.hi)
        if self.integer:
            n = int(self.hi) - int(self.lo) + 1
            return int(self.lo) + min(int(u * n), n - 1)
        return float(self.lo + u * (self.hi - self.lo))

    def to_value(self) -> Any:
        lo, hi = (int(self.lo), int(self.hi)) if self.integer else (self.lo, self.hi)
        return lo if lo == hi else [lo, hi]


@dataclass(frozen=True)
class Choice:
    """Named options with weights (normalised when drawing)."""

    options: tuple[tuple[str, float], ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.options)

    def draw(self, u: float) -> str:
        w = np.array([wt for _, wt in self.options], dtype=float)
        cum = np.cumsum(w / w.sum())
        k = int(np.searchsorted(cum, u, side="right"))
        return self.options[min(k, len(self.options) - 1)][0]

    def to_value(self) -> Any:
        return {n: (int(w) if float(w).is_integer() else w) for n, w in self.options}


def _spec(kind: str, lo: float = -math.inf, hi: float = math.inf, *, strict_lo: bool = False,
          names: tuple[str, ...] = (), doc: str = "") -> dict:
    return {"kind": kind, "lo": lo, "hi": hi, "strict_lo": strict_lo, "names": names,
            "doc": doc}


def _r(lo: float, hi: float | None = None, integer: bool = False) -> Range:
    return Range(lo, lo if hi is None else hi, integer)


def _c(**weights: float) -> Choice:
    return Choice(tuple(weights.items()))


def _f(default: Any, kind: str, lo: float = -math.inf, hi: float = math.inf, **kw) -> Any:
    return field(default=default, metadata=_spec(kind, lo, hi, **kw))


# ---------------------------------------------------------------------------- sections
@dataclass(frozen=True)
class Split(Mapping):
    """Scene split fractions; also a read-only mapping {train, val, test}."""

    train: float = _f(0.8, "float", 0.0, 1.0)
    val: float = _f(0.1, "float", 0.0, 1.0)
    test: float = _f(0.1, "float", 0.0, 1.0)

    def __getitem__(self, key: str) -> float:
        if key not in ("train", "val", "test"):
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(("train", "val", "test"))

    def __len__(self) -> int:
        return 3


@dataclass(frozen=True)
class GridConfig:
    rows: Range = _f(_r(8, 16, True), "irange", 3, 4096)
    cols: Range = _f(_r(8, 16, True), "irange", 3, 4096)
    spacing: Range = _f(_r(0.02, 0.03), "range", 0.0, 10.0, strict_lo=True)


@dataclass(frozen=True)
class MaterialConfig:
    # -- the realistic material (the default): stiffness derived from a weight strain
    #: areal density of the cloth, kg/m^2 (cotton ~0.1-0.3); vertex mass = density * spacing^2
    density: Range | None = _f(_r(0.1, 0.4), "range", 0.0, 1e4, strict_lo=True)
    #: target strain of the top springs under the cloth's own weight (k_struct derives from it)
    weight_strain: Range | None = _f(_r(0.01, 0.05), "range", 0.0, 1.0, strict_lo=True)
    shear_ratio: Range | None = _f(_r(0.1, 0.3), "range", 0.0, 10.0)
    bend_ratio: Range | None = _f(_r(0.01, 0.05), "range", 0.0, 10.0)
    #: spring damping as a fraction of the largest stable spring damping at the scene's
    #: substep (the combined condition omega^2 dt^2 + 2 gamma dt < 4; `material_of`)
    spring_damping: Range = _f(_r(0.0, 0.05), "range", 0.0, 1.0)
    #: global velocity damping c (1/s) of a = a_pre - c v
    damping: Range = _f(_r(0.2, 1.0), "range", 0.0)
    #: Provot strain limit tau (0 = off): springs longer than (1 + tau) L are shortened, a
    #: safety net swept until within strain_tolerance (relative), at most strain_iterations
    strain_limit: float = _f(0.1, "float", 0.0, 10.0)
    strain_iterations: int = _f(100, "int", 1, 10000)
    strain_tolerance: float = _f(1e-3, "float", 0.0, 1.0, strict_lo=True)
    #: Coulomb friction coefficient of contacts (ground, sphere)
    friction: Range = _f(_r(0.0, 0.5), "range", 0.0, 10.0)
    #: a scene whose springs stretch past this multiple of their rest length is rejected
    max_stretch: float = _f(3.0, "float", 1.0, math.inf, strict_lo=True)
    #: substeps are chosen so the stiffness and global damping use at most this fraction of
    #: the stable substep (the rest is the spring damping's room)
    stability_margin: float = _f(0.9, "float", 0.0, 1.0, strict_lo=True)
    # -- an explicit material (the study's): the stiffness itself, N/m, and the vertex mass,
    #: kg, drawn as given (all four together, instead of the four keys above; `EXPLICIT`)
    k_struct: Range | None = _f(None, "range", 0.0, 1e9, strict_lo=True)
    k_shear: Range | None = _f(None, "range", 0.0, 1e9)
    k_bend: Range | None = _f(None, "range", 0.0, 1e9)
    mass: Range | None = _f(None, "range", 0.0, 1e4, strict_lo=True)

    @property
    def explicit(self) -> bool:
        """Whether the stiffness and mass are given (not derived from a weight strain)."""
        return self.k_struct is not None


#: the keys of an explicit material, and the realistic material's keys they replace
EXPLICIT = ("k_struct", "k_shear", "k_bend", "mass")
DERIVED = ("density", "weight_strain", "shear_ratio", "bend_ratio")


@dataclass(frozen=True)
class PinConfig:
    modes: Choice = _f(_c(two_corners=2, one_corner=1, top_edge=1, handle=1, none=1), "choice",
                       names=PIN_MODES)
    #: handle amplitude as a fraction of the cloth's larger side
    handle_amplitude: Range = _f(_r(0.05, 0.2), "range", 0.0)
    handle_frequency: Range = _f(_r(0.5, 2.0), "range", 0.0)


@dataclass(frozen=True)
class WindConfig:
    modes: Choice = _f(_c(off=1, constant=1, gusty=1), "choice", names=WIND_MODES)
    speed: Range = _f(_r(1.0, 6.0), "range", 0.0)
    #: elevation of the wind direction above the horizontal, radians
    elevation: Range = _f(_r(-0.2, 0.2), "range", -math.pi / 2, math.pi / 2)
    #: drag per unit cloth area, kg/(m^2 s); vertex drag = drag * spacing^2
    drag: Range = _f(_r(0.05, 0.3), "range", 0.0)
    gust_amplitude: Range = _f(_r(0.3, 1.0), "range", 0.0)
    gust_frequency: Range = _f(_r(0.3, 2.0), "range", 0.0)


@dataclass(frozen=True)
class OrientationConfig:
    modes: Choice = _f(_c(horizontal=1, vertical=1, tilted=1), "choice", names=ORIENTATIONS)
    tilt: Range = _f(_r(0.2, 1.3), "range", -math.pi, math.pi)
    #: initial noise amplitude as a fraction of the spacing
    perturbation: Range = _f(_r(0.0, 0.05), "range", 0.0, 0.45)


@dataclass(frozen=True)
class SphereConfig:
    probability: float = _f(0.3, "float", 0.0, 1.0)
    #: radius as a fraction of the cloth's smaller side
    radius: Range = _f(_r(0.15, 0.35), "range", 0.0, 0.5, strict_lo=True)
    #: how far (fraction of the radius) the sphere reaches through the hanging cloth's plane
    overlap: Range = _f(_r(0.1, 0.4), "range", 0.0, 1.0)
    #: sideways offset of the centre as a fraction of the cloth width
    offset: Range = _f(_r(-0.25, 0.25), "range", -1.0, 1.0)
    #: depth of the centre below the top edge, fraction of the hanging length
    depth: Range = _f(_r(0.4, 0.75), "range", 0.0, 2.0)


@dataclass(frozen=True)
class GroundConfig:
    #: probability of a ground plane under a pinned cloth (pin 'none' always has one)
    probability: float = _f(0.2, "float", 0.0, 1.0)
    #: ground depth below the top edge, as a fraction of the hanging length (pinned cloths)
    height: Range = _f(_r(0.85, 1.2), "range", 0.0, 10.0)
    #: fall height of an unpinned cloth above the ground, fraction of its larger side
    drop: Range = _f(_r(0.05, 0.4), "range", 0.0, 10.0)


@dataclass(frozen=True)
class CollisionConfig:
    """Self-collision (`[collision]`); a config without the section draws and writes
    exactly what it did before the section existed."""

    #: self-collision in every scene (false: the collision-free physics exactly)
    self: bool = _f(False, "bool")
    #: collision thickness, the distance layers are kept apart, as a fraction of the spacing
    thickness: Range = _f(_r(0.2), "range", 0.0, 0.5, strict_lo=True)
    #: Coulomb friction coefficient between layers of the cloth
    friction: Range = _f(_r(0.3), "range", 0.0, 10.0)


@dataclass(frozen=True)
class TimeConfig:
    dt: float = _f(0.001, "float", 0.0, 1.0, strict_lo=True)
    n_steps: Range = _f(_r(300, 300, True), "irange", 1, 10**9)
    save_every: Range = _f(_r(5, 5, True), "irange", 1, 10**9)
    #: a config whose stiffest scene would need more substeps per dt is refused
    max_substeps: int = _f(64, "int", 1, 100000)
    #: "stable": the fewest substeps the material is stable at; "auto": from there, doubled
    #: until the truth moves at most convergence.target at twice the substeps (`convergence`)
    substeps: str = _f("stable", "name", names=SUBSTEP_RULES)


@dataclass(frozen=True)
class ConvergenceConfig:
    """The truth's own accuracy (`swatch.factory.convergence`): each scene is also simulated
    at twice its substeps and the difference recorded in dataset.json (about 2x the solve)."""

    check: bool = _f(True, "bool")
    #: rel_rmse between the truth and the truth at twice the substeps that time.substeps =
    #: "auto" must reach at the scene's last step (and the bar dataset.json counts scenes over)
    target: float = _f(1e-3, "float", 0.0, 1.0, strict_lo=True)
    #: time.substeps = "auto" doubles at most this often before the scene fails by name
    max_doublings: int = _f(5, "int", 0, 10)


@dataclass(frozen=True)
class DesignConfig:
    """How the scenes cover the box of the ranges (`swatch.factory.design`): `random` draws
    each scene on its own; `lhs` stratifies every parameter over the n scenes; `corners`
    takes the box's corners (and edge midpoints); `corners_every` mixes corners in."""

    kind: str = _f("random", "name", names=design_.KINDS)
    #: slot names (`design.SLOTS`); lhs: empty means every slot the config draws
    params: tuple[str, ...] = _f((), "names", names=design_.SLOTS)
    midpoints: bool = _f(False, "bool")  #: corners: the edge midpoints too
    #: random or lhs: every k-th scene on a corner of the named ranges, in turn (0: off)
    corners_every: int = _f(0, "int", 0, 10**9)


SECTIONS: dict[str, type] = {
    "split": Split, "grid": GridConfig, "material": MaterialConfig, "pin": PinConfig,
    "wind": WindConfig, "orientation": OrientationConfig, "sphere": SphereConfig,
    "ground": GroundConfig, "time": TimeConfig, "convergence": ConvergenceConfig,
    "design": DesignConfig, "collision": CollisionConfig}
#: keys added after datasets of this format existed: left out of `identity()` at their
#: defaults, so every earlier config hashes (and its shards embed) exactly what it did
LATE_KEYS = (("time", "substeps"), ("convergence", "check"), ("convergence", "target"),
             ("convergence", "max_doublings"), ("design", "kind"), ("design", "params"),
             ("design", "midpoints"), ("design", "corners_every"))
#: sections left out of `DatasetConfig.to_dict` when at their defaults (added later, so the
#: configs written before them keep their text and hash)
OPTIONAL_SECTIONS = ("collision",)


@dataclass(frozen=True)
class DatasetConfig:
    """A whole dataset: its name, seed, size, sharding, splits and per-parameter ranges."""

    name: str
    n_scenes: int
    seed: int = 0
    scenes_per_shard: int = 4
    compression: str = "gzip"  # of the shards' x, v, a_pre: gzip, lzf or none (factory.shards)
    split: Split = field(default_factory=Split)
    grid: GridConfig = field(default_factory=GridConfig)
    material: MaterialConfig = field(default_factory=MaterialConfig)
    pin: PinConfig = field(default_factory=PinConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    orientation: OrientationConfig = field(default_factory=OrientationConfig)
    sphere: SphereConfig = field(default_factory=SphereConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    time: TimeConfig = field(default_factory=TimeConfig)
    convergence: ConvergenceConfig = field(default_factory=ConvergenceConfig)
    design: DesignConfig = field(default_factory=DesignConfig)
    collision: CollisionConfig = field(default_factory=CollisionConfig)

    @property
    def n_shards(self) -> int:
        return -(-self.n_scenes // self.scenes_per_shard)

    def shard_of(self, index: int) -> int:
        return index // self.scenes_per_shard

    def shard_range(self, shard: int) -> range:
        """Scene indices of one shard."""
        a = shard * self.scenes_per_shard
        return range(a, min(a + self.scenes_per_shard, self.n_scenes))

    def to_dict(self) -> dict:
        """Plain TOML/JSON-able dict; `load_config(cfg.to_dict()) == cfg`."""
        out: dict[str, Any] = {"name": self.name, "seed": self.seed, "n_scenes": self.n_scenes,
                               "scenes_per_shard": self.scenes_per_shard,
                               "compression": self.compression}
        for sec in SECTIONS:  # a key the config leaves unused (None) is not written
            obj = getattr(self, sec)
            if sec in OPTIONAL_SECTIONS and obj == SECTIONS[sec]():
                continue
            out[sec] = {f.name: _to_value(getattr(obj, f.name)) for f in fields(obj)
                        if getattr(obj, f.name) is not None}
        return out

    def identity(self) -> dict:
        """`to_dict` without the `LATE_KEYS` at their defaults (and tables left empty by
        that): what the config hash and the shards' `config` attribute are made of."""
        d = self.to_dict()
        for sec, key in LATE_KEYS:
            if d[sec][key] == _to_value(getattr(type(getattr(self, sec))(), key)):
                del d[sec][key]
        late = {sec for sec, _ in LATE_KEYS}
        return {k: v for k, v in d.items() if v != {} or k not in late}

    def replace(self, **changes: Any) -> DatasetConfig:
        """A copy with top-level keys or whole sections (as dicts) replaced, re-validated."""
        d = self.to_dict()
        for k, v in changes.items():
            if isinstance(v, Mapping) and isinstance(d.get(k), dict):
                d[k] = {**d[k], **dict(v)}
            else:
                d[k] = v
        return load_config(d)


def _to_value(v: Any) -> Any:
    if isinstance(v, tuple):  # design.params
        return list(v)
    return v.to_value() if isinstance(v, (Range, Choice)) else v


# ---------------------------------------------------------------------------- parsing
def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_bounds(key: str, v: float, spec: dict) -> None:
    lo, hi = spec["lo"], spec["hi"]
    if not math.isfinite(v):
        raise ConfigError(f"{key}: {v!r} is not finite")
    if v < lo or (spec["strict_lo"] and v <= lo):
        op = ">" if spec["strict_lo"] else ">="
        raise ConfigError(f"{key}: {v!r} out of range (must be {op} {lo:g})")
    if v > hi:
        raise ConfigError(f"{key}: {v!r} out of range (must be <= {hi:g})")


def _parse_value(key: str, v: Any, spec: dict) -> Any:
    kind = spec["kind"]
    if kind in ("range", "irange"):
        integer = kind == "irange"
        vals = list(v) if isinstance(v, (list, tuple)) else [v]
        if len(vals) not in (1, 2):
            raise ConfigError(f"{key}: a range is a number or [lo, hi], got {v!r}")
        for t in vals:
            if integer and not (isinstance(t, int) and not isinstance(t, bool)):
                raise ConfigError(f"{key}: expected an integer or [lo, hi] of integers, "
                                  f"got {v!r}")
            if not _is_num(t):
                raise ConfigError(f"{key}: expected a number or [lo, hi] of numbers, got {v!r}")
            _check_bounds(key, t, spec)
        lo, hi = vals[0], vals[-1]
        if lo > hi:
            raise ConfigError(f"{key}: empty range [{lo}, {hi}] (lo > hi)")
        return Range(int(lo), int(hi), True) if integer else Range(float(lo), float(hi))
    if kind == "choice":
        names = spec["names"]
        if isinstance(v, str):
            v = [v]
        if isinstance(v, (list, tuple)):
            items = [(n, 1.0) for n in v]
        elif isinstance(v, Mapping):
            items = list(v.items())
        else:
            raise ConfigError(f"{key}: expected a list of names or a table of weights, "
                              f"got {v!r}")
        if not items:
            raise ConfigError(f"{key}: needs at least one option of {list(names)}")
        seen = set()
        for n, w in items:
            if n not in names:
                raise ConfigError(f"{key}: unknown option {n!r} (choose from {list(names)})")
            if n in seen:
                raise ConfigError(f"{key}: option {n!r} given twice")
            seen.add(n)
            if not _is_num(w) or not math.isfinite(w) or w < 0:
                raise ConfigError(f"{key}.{n}: weight must be a non-negative number, got {w!r}")
        if sum(w for _, w in items) <= 0:
            raise ConfigError(f"{key}: the weights sum to zero")
        items.sort(key=lambda it: names.index(it[0]))  # canonical order: draws never depend
        return Choice(tuple((n, float(w)) for n, w in items))  # on how the file listed them
    if kind == "float":
        if not _is_num(v):
            raise ConfigError(f"{key}: expected a number, got {v!r}")
        _check_bounds(key, v, spec)
        return float(v)
    if kind == "bool":
        if not isinstance(v, bool):
            raise ConfigError(f"{key}: expected true or false, got {v!r}")
        return v
    if kind == "name":
        if v not in spec["names"]:
            raise ConfigError(f"{key}: expected one of {list(spec['names'])}, got {v!r}")
        return v
    if kind == "names":
        if not (isinstance(v, (list, tuple)) and all(isinstance(t, str) for t in v)):
            raise ConfigError(f"{key}: expected a list of names, got {v!r}")
        for t in v:
            if t not in spec["names"]:
                raise ConfigError(f"{key}: unknown parameter {t!r} (valid: "
                                  f"{', '.join(spec['names'])})")
        return tuple(v)
    if kind == "int":
        if not (isinstance(v, int) and not isinstance(v, bool)):
            raise ConfigError(f"{key}: expected an integer, got {v!r}")
        _check_bounds(key, v, spec)
        return int(v)
    raise AssertionError(kind)


def _parse_section(name: str, cls: type, d: Any) -> Any:
    if not isinstance(d, Mapping):
        raise ConfigError(f"{name}: expected a table, got {d!r}")
    fs = {f.name: f for f in fields(cls)}
    unknown = sorted(set(d) - set(fs))
    if unknown:
        raise ConfigError(f"{name}.{unknown[0]}: unknown key (known: {sorted(fs)})")
    kw = {k: _parse_value(f"{name}.{k}", d[k], fs[k].metadata) for k in d}
    return cls(**kw)


TOP_KEYS = {"name", "seed", "n_scenes", "scenes_per_shard", "compression"}
COMPRESSIONS = ("lzf", "gzip", "none")


def load_config(src: str | Path | Mapping) -> DatasetConfig:
    """Load and validate a config from a TOML path, TOML text path-like, or a dict."""
    if isinstance(src, Mapping):
        d = dict(src)
        where = "config"
    else:
        p = Path(src)
        try:
            with open(p, "rb") as fh:
                d = tomllib.load(fh)
        except FileNotFoundError:
            raise ConfigError(f"config file {str(p)!r} not found") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise ConfigError(f"{p}: not valid TOML: {e}") from None
        except OSError as e:  # a directory, no permission
            raise ConfigError(f"config file {str(p)!r}: cannot be read: {e.strerror}") from None
        where = str(p)
    try:
        return _from_dict(d)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None


def _from_dict(d: Mapping) -> DatasetConfig:
    unknown = sorted(set(d) - TOP_KEYS - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown key (known: {sorted(TOP_KEYS | set(SECTIONS))})")
    for k in ("name", "n_scenes"):
        if k not in d:
            raise ConfigError(f"{k}: required key missing")
    name = d["name"]
    if not isinstance(name, str) or not name or any(ch in name for ch in "/\\\0"):
        raise ConfigError(f"name: expected a non-empty string without slashes, got {name!r}")
    top = {}
    for k, lo in (("seed", 0), ("n_scenes", 1), ("scenes_per_shard", 1)):
        if k in d:
            v = d[k]
            if not (isinstance(v, int) and not isinstance(v, bool)) or v < lo:
                raise ConfigError(f"{k}: expected an integer >= {lo}, got {v!r}")
            top[k] = v
    if "compression" in d:
        if d["compression"] not in COMPRESSIONS:
            raise ConfigError(f"compression: expected one of {list(COMPRESSIONS)}, got "
                              f"{d['compression']!r}")
        top["compression"] = d["compression"]
    if top.get("seed", 0) >= 2**63:
        raise ConfigError(f"seed: {top['seed']} too large (must be < 2**63)")
    secs = {s: _parse_section(s, cls, d.get(s, {})) for s, cls in SECTIONS.items()}
    secs["material"] = _material_mode(d.get("material", {}), secs["material"])
    cfg = DatasetConfig(name=name, **top, **secs)
    _validate(cfg)
    return cfg


def _material_mode(given: Mapping, m: MaterialConfig) -> MaterialConfig:
    """The realistic material (stiffness from a weight strain) or an explicit one (stiffness
    and mass given): never a mix, and an explicit one complete; refused by key."""
    explicit = [k for k in EXPLICIT if k in given]
    if not explicit:
        return m
    mixed = [k for k in DERIVED if k in given]
    if mixed:
        raise ConfigError(f"material.{mixed[0]}: not with material.{explicit[0]}: an explicit "
                          f"material (k_struct, k_shear, k_bend in N/m, mass in kg per vertex) "
                          f"replaces {', '.join(DERIVED)}; give one or the other")
    missing = [k for k in EXPLICIT if k not in given]
    if missing:
        raise ConfigError(f"material.{missing[0]}: required with material.{explicit[0]} (an "
                          f"explicit material gives all of {', '.join(EXPLICIT)})")
    return dataclasses.replace(m, **{k: None for k in DERIVED})


def _validate(cfg: DatasetConfig) -> None:
    """Cross-key checks: ranges that no scene could satisfy are refused here, not mid-run."""
    s = cfg.split
    if abs(s.train + s.val + s.test - 1.0) > 1e-9:
        raise ConfigError(f"split: train + val + test = {s.train + s.val + s.test:g}, must be 1")
    t, m = cfg.time, cfg.material
    if t.save_every.hi > t.n_steps.lo:
        raise ConfigError(f"time.save_every: {t.save_every.to_value()} exceeds the smallest "
                          f"time.n_steps {t.n_steps.lo}")
    # explicit stability: the stiffest and most damped scene the ranges allow must be
    # steppable within time.max_substeps (substeps follow the material, never the reverse)
    by_damping = substeps_for(0.0, m.damping.hi, t.dt, m.stability_margin)
    if by_damping > t.max_substeps:
        raise ConfigError(f"material.damping: {m.damping.hi:g} 1/s alone needs {by_damping} "
                          f"substeps of time.dt={t.dt:g} to be stable, more than "
                          f"time.max_substeps={t.max_substeps}")
    worst, where = worst_substeps(cfg)
    if worst > t.max_substeps:
        fix = ("lower material.k_struct / k_shear / k_bend's upper bound, raise material.mass's "
               "lower bound" if m.explicit else "raise material.weight_strain or "
               "material.density's lower bound, lower grid.rows / grid.cols")
        raise ConfigError(
            f"time.max_substeps: the stiffest scene these ranges allow ({where}) needs {worst} "
            f"substeps of time.dt={t.dt:g} to be stable, more than {t.max_substeps}; {fix}, "
            f"material.damping or time.dt, or raise time.max_substeps")
    if m.max_stretch <= 1.0 + m.strain_limit and m.strain_limit > 0:
        raise ConfigError(f"material.max_stretch: {m.max_stretch:g} is not above the strain "
                          f"limit 1 + {m.strain_limit:g}: every scene would be rejected")
    if (msg := design_.problem(cfg)) is not None:
        raise ConfigError(msg)
