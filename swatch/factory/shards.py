"""Sharded HDF5 datasets: write one shard, read scenes back, verify against dataset.json.

Layout (DESIGN, "Shards"): `<dataset>/shard-00000.h5, ...` and `<dataset>/dataset.json`. Scene
`i` lives in shard `i // scenes_per_shard` as the group `/scenes/<i:06d>` with `x`, `v`, `a_pre`
float32 `(frames, V, 3)`, `rest` float32 `(V, 3)`, `pinned` bool `(V,)`, every Scene parameter
as an attribute plus `scene_json`. Root attributes: `format_version`, `config` (JSON), `shard`,
`first`, `stop`, `rejected` (JSON list).

Shards are byte-identical whatever rank wrote them: fixed HDF5 format bounds (`libver`), no
object timestamps (`track_times=False`), creation order tracked, fixed chunk shapes (a function of
the array shape only) and fixed filters (shuffle + deflate level 1 by default: every HDF5 build
reads it, `h5dump` included). A shard is built in memory (HDF5's core driver), written under a
temporary name by `swatch.atomic` (a full disk is one clean error there, where HDF5 itself was
seen to crash), renamed, and only then gets its sidecar record `shard-00000.json`, so after a
kill every shard with a matching sidecar is known complete. Reading a shard this process did
not write goes through `swatch.h5safe` first (a child process opens it).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from swatch.core import h5safe
from swatch.core.atomic import (  # noqa: F401 (re-exported)
    hdf5_image,
    sha256_bytes,
    sha256_file,
    write_bytes_atomic,
    write_json_atomic,
)
from swatch.factory import convergence, design
from swatch.factory.config import FORMAT_VERSION, DatasetConfig, load_config
from swatch.factory.crossings import first_crossing
from swatch.factory.scene import Scene
from swatch.factory.solver import Physics, SolverError, Trajectory, simulate

LIBVER = ("v110", "v110")
#: Shuffled float32 physics compresses ~20% at any deflate level. Measured on 12 train.toml
#: scenes (x, v, a_pre written in one process, best of 3; docs/performance.md): level 1 81.3% of
#: the raw bytes at 59 MB/s, level 2 81.1% at 57, level 4 80.4% at 50, level 6 80.0% at 37;
#: without shuffle 89.7% at 39 MB/s. Level 1 with shuffle is the fastest and nearly the smallest.
GZIP_LEVEL = 1
#: `compression` of a dataset config -> h5py filter options for the (frames, V, 3) arrays:
#: gzip (deflate + shuffle, the default: in every HDF5 build), lzf (h5py's own filter 32000:
#: 1.8x faster to write, 86% of raw, but only h5py reads it, and its output is not
#: reproducible byte for byte: h5py's liblzf leaves its hash table uninitialised, so the same
#: values compress to different valid bytes from one call to the next), none.
COMPRESSION = {"lzf": {"compression": "lzf", "shuffle": True},
               "gzip": {"compression": "gzip", "compression_opts": GZIP_LEVEL, "shuffle": True},
               "none": {}}
#: chunk size: 16 KiB chunks stored 83.4% at the same speed, 256 KiB and 1 MiB 80% but 20%
#: slower to write (same measurement)
CHUNK_BYTES = 1 << 16
META_NAME = "dataset.json"


class DatasetError(ValueError):
    """A dataset directory is missing, incomplete or inconsistent; says which file and why."""


class SceneNotFound(DatasetError, KeyError):
    """A scene index the dataset does not hold (or rejected); names it. A KeyError too, for
    callers that look scenes up like a mapping."""

    def __str__(self) -> str:  # the message, without KeyError's quotes
        return str(self.args[0]) if self.args else ""


def shard_name(shard: int) -> str:
    return f"shard-{shard:05d}.h5"


def sidecar_name(shard: int) -> str:
    return f"shard-{shard:05d}.json"


def scene_key(index: int) -> str:
    return f"{index:06d}"


def config_json(config: DatasetConfig) -> str:
    """Canonical JSON of a config: what shards embed and what `config_sha256` hashes (its
    `identity`: keys added later are absent at their defaults, so older hashes hold)."""
    return json.dumps(config.identity(), sort_keys=True)


def config_sha256(config: DatasetConfig) -> str:
    return hashlib.sha256(f"{FORMAT_VERSION}\n{config_json(config)}".encode()).hexdigest()


# ---------------------------------------------------------------------------- scene data
@dataclass(frozen=True)
class SceneData:
    """One stored scene: saved states float32 `(frames, V, 3)`, rest layout, pin mask."""

    index: int
    scene: Scene
    x: np.ndarray
    v: np.ndarray
    a_pre: np.ndarray
    rest: np.ndarray
    pinned: np.ndarray
    #: the largest spring stretch |d|/L the ground truth reaches (DESIGN's stable_steps bound)
    gt_max_stretch: float = float("nan")

    @property
    def n_frames(self) -> int:
        return int(self.x.shape[0])

    @property
    def times(self) -> np.ndarray:
        """Simulated time of every frame, seconds."""
        return np.arange(self.n_frames) * self.scene.save_every * self.scene.dt


@dataclass(frozen=True)
class ShardInfo:
    """A shard's entry in dataset.json: scene range `[first, stop)` and accepted scenes."""

    name: str
    first: int
    stop: int
    sha256: str
    scenes: tuple[int, ...]
    size: int = 0
    rejected: tuple[int, ...] = field(default=())


# ---------------------------------------------------------------------------- writing
def _chunks(shape: tuple[int, ...]) -> tuple[int, ...]:
    """Whole frames per chunk, about CHUNK_BYTES of float32: a function of the shape only."""
    per_frame = int(np.prod(shape[1:])) * 4
    return (max(1, min(shape[0], CHUNK_BYTES // max(per_frame, 1))), *shape[1:])


def _put(group: h5py.Group, name: str, data: np.ndarray, compression: str = "gzip") -> None:
    kw: dict[str, Any] = {"track_times": False}
    if data.ndim == 3 and data.size:
        kw.update(chunks=_chunks(data.shape), **COMPRESSION[compression])
    group.create_dataset(name, data=data, **kw)


def _write_scene(scenes: h5py.Group, traj, gt_max: float, compression: str = "gzip") -> None:
    s = traj.scene
    strain = dict(getattr(traj, "strain", {}) or {})
    g = scenes.create_group(scene_key(s.index), track_order=True)
    for name in ("x", "v", "a_pre"):
        _put(g, name, np.ascontiguousarray(getattr(traj, name), dtype=np.float32), compression)
    _put(g, "rest", np.ascontiguousarray(traj.rest, dtype=np.float32))
    _put(g, "pinned", np.ascontiguousarray(traj.pinned, dtype=bool))
    for k, v in s.to_dict().items():
        g.attrs[k] = np.asarray(v, dtype=np.float64) if isinstance(v, list) else v
    g.attrs["scene_json"] = s.to_json()
    g.attrs["gt_max_stretch"] = float(gt_max)
    for k, v in sorted(strain.items()):  # the strain limit's work (solver.strain_record)
        g.attrs[f"strain_limit_{k}"] = v


def ground_truth_max_stretch(traj) -> float:
    """Largest spring stretch of the scene's ground truth: over every solver step as
    `simulate` recorded it (which covers the saved frames); a trajectory built without the
    record is measured on its saved frames (float64, before the cast)."""
    every = float(getattr(traj, "max_stretch", float("nan")))
    if np.isfinite(every):
        return every
    ph = Physics(traj.scene)
    return max(ph.max_stretch(x) for x in traj.x)


@dataclass
class ShardTimes:
    simulate: float = 0.0
    write: float = 0.0
    #: the truth at twice the substeps (and the auto substeps' search)
    converge: float = 0.0


def build_shard(out_dir: str | Path, config: DatasetConfig, shard: int, scenes: list[Scene],
                times: ShardTimes | None = None, on_scene=None, stop=None) -> dict | None:
    """Simulate `scenes` (in index order) into `shard-<shard>.h5`; return its sidecar record.

    Unstable scenes (`SolverError`), and self-colliding scenes that pass through themselves in
    a saved frame (`crossings.first_crossing`), are recorded under `rejected` with the reason
    and left out of the file. The shard is built in memory, written under a temporary name and
    renamed when complete, and then its sidecar `shard-<shard>.json` is written (atomically). `stop`
    (a callable) is asked before each scene: once true, the shard is abandoned (nothing is
    written) and None is returned.
    """
    out_dir = Path(out_dir)
    times = times if times is not None else ShardTimes()
    first, stop_ = config.shard_range(shard).start, config.shard_range(shard).stop
    final = out_dir / shard_name(shard)
    accepted, rejected, activity, converged = [], [], [], []

    def build(f: h5py.File) -> None:
        t0 = time.perf_counter()
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["config"] = config_json(config)
        f.attrs["shard"] = shard
        f.attrs["first"] = first
        f.attrs["stop"] = stop_
        grp = f.create_group("scenes", track_order=True)
        times.write += time.perf_counter() - t0
        for s in scenes:
            if stop is not None and stop():
                raise _Abandoned
            try:
                s, traj, gt_max, conv = _solve(s, config, times)
            except SolverError as e:
                rejected.append({"index": s.index, "shard": shard, "step": int(e.step),
                                 "reason": e.reason})
                traj = None
            if traj is not None:
                activity.append({"index": s.index, "substeps": s.substeps,
                                 **{k: traj.strain[k] for k in ("activity", "unconverged",
                                                                "residual")}})
                if conv is not None:
                    converged.append(conv)
            t1 = time.perf_counter()
            if traj is not None:
                _write_scene(grp, traj, gt_max, config.compression)
                if design.params(config):  # which corner / stratum (random: no attribute)
                    grp[scene_key(s.index)].attrs["design_point"] = json.dumps(
                        design.point(config, s.seed, s.index), sort_keys=True)
                accepted.append(s.index)
                times.write += time.perf_counter() - t1
            del traj
            if on_scene is not None:
                on_scene(s.index)
        f.attrs["rejected"] = json.dumps(rejected, sort_keys=True)

    try:
        image = hdf5_image(build, libver=LIBVER, track_order=True)
    except _Abandoned:
        return None
    t0 = time.perf_counter()
    write_bytes_atomic(final, image)
    h5safe.trust(final)
    record = {"name": final.name, "shard": shard, "first": first, "stop": stop_,
              "sha256": sha256_bytes(image), "size": len(image), "scenes": accepted,
              "rejected": rejected, "strain_limit": activity,
              "config_sha256": config_sha256(config)}
    if convergence.wanted(config):
        record["truth_convergence"] = converged
    write_json_atomic(out_dir / sidecar_name(shard), record)
    times.write += time.perf_counter() - t0
    return record


def _solve(s: Scene, config: DatasetConfig, times: ShardTimes
           ) -> tuple[Scene, Trajectory, float, dict | None]:
    """Simulate one scene: (the scene as run, its trajectory, its largest stretch, its
    truth-convergence record or None). With `time.substeps = "auto"` the substeps are chosen
    first (the scene as run then differs from the sampled one in `substeps` only)."""
    t0 = time.perf_counter()
    conv = None
    if config.time.substeps == "auto":
        s, conv = convergence.choose_substeps(s, config.convergence)
    t1 = time.perf_counter()
    times.converge += t1 - t0
    try:
        traj = simulate(s)
        gt_max = ground_truth_max_stretch(traj)
        if s.self_collision:  # a layer the proximity response let through: refused, not saved
            hit = first_crossing(traj.x, s.rows, s.cols)
            if hit is not None:
                raise SolverError(s.index, hit[0] * s.save_every,
                                  f"passed through itself: {hit[1]} edge-triangle crossings "
                                  f"in frame {hit[0]}")
    finally:  # a rejected scene's time counts too
        t2 = time.perf_counter()
        times.simulate += t2 - t1
    if conv is None and config.convergence.check:
        conv = convergence.check(traj)
        times.converge += time.perf_counter() - t2
    return s, traj, gt_max, conv


class _Abandoned(Exception):
    """A shard given up at a scene boundary on a stop request (nothing of it is written)."""


def completed_shard(out_dir: str | Path, config: DatasetConfig, shard: int) -> dict | None:
    """The sidecar record of a shard already complete and intact, or None if it must be redone.

    Complete means: the sidecar exists, was written for this very config, and the shard file
    has the recorded size and sha256 (so truncated, altered or missing shards are redone, and
    so is a shard that is a symbolic link).
    """
    out_dir = Path(out_dir)
    side = out_dir / sidecar_name(shard)
    path = out_dir / shard_name(shard)
    try:
        rec = json.loads(side.read_text())
    except (OSError, ValueError):
        return None
    r = config.shard_range(shard)
    if (not isinstance(rec, dict) or rec.get("config_sha256") != config_sha256(config)
            or rec.get("first") != r.start or rec.get("stop") != r.stop):
        return None
    try:
        if path.is_symlink() or path.stat().st_size != rec.get("size"):
            return None  # a link is redone: the new shard replaces the link, not its target
    except OSError:
        return None
    return rec if sha256_file(path) == rec.get("sha256") else None


def dataset_meta(config: DatasetConfig, records: Iterable[dict]) -> dict:
    """The dataset.json document: no timestamps or rank-dependent fields (byte-identical)."""
    recs = sorted(records, key=lambda r: r["shard"])
    if [r["shard"] for r in recs] != list(range(config.n_shards)):
        raise RuntimeError(f"expected records for shards 0..{config.n_shards - 1}, got "
                           f"{[r['shard'] for r in recs]}")
    shards = [{k: r[k] for k in ("name", "first", "stop", "sha256", "size", "scenes")}
              | {"rejected": [q["index"] for q in r["rejected"]]} for r in recs]
    rejected = [q for r in recs for q in r["rejected"]]
    n_acc = sum(len(r["scenes"]) for r in recs)
    per_scene = [q for r in recs for q in r.get("strain_limit", [])]
    meta = {"format_version": FORMAT_VERSION, "name": config.name, "seed": config.seed,
            "n_scenes": config.n_scenes, "scenes_per_shard": config.scenes_per_shard,
            "config": config.identity(), "config_sha256": config_sha256(config),
            "shards": shards, "rejected": rejected,
            "strain_limit": strain_limit_summary(per_scene),
            "counts": {"scenes": config.n_scenes, "accepted": n_acc,
                       "rejected": len(rejected), "shards": len(shards)}}
    if (point_set := design.record(config)) is not None:  # random: absent, as it always was
        meta["design"] = point_set
    # shards made before the check have no record: their dataset keeps the dataset.json it
    # had (models are stamped with its checksum), so they are not redone to get one
    if convergence.wanted(config) and any("truth_convergence" in r for r in recs):
        per = [q for r in recs for q in r.get("truth_convergence", [])]
        meta["truth_convergence"] = convergence.summary(per, config.convergence,
                                                        config.time.substeps)
        meta["truth_convergence"]["scenes_unrecorded"] = n_acc - len(per)
    return meta


def strain_limit_summary(per_scene: list[dict]) -> dict:
    """dataset.json's account of the strain limit: per scene its activity (fraction of
    spring-substeps corrected), substeps that hit the sweep cap and residual strain, and the
    median / largest activity over scenes and the substeps per step they ran at."""
    per_scene = sorted(per_scene, key=lambda q: q["index"])
    act = np.array([q["activity"] for q in per_scene], dtype=float)
    sub = np.array([q["substeps"] for q in per_scene], dtype=float)
    return {"activity_median": float(np.median(act)) if act.size else 0.0,
            "activity_max": float(act.max()) if act.size else 0.0,
            "scenes_unconverged": int(sum(q["unconverged"] > 0 for q in per_scene)),
            "substeps_mean": float(sub.mean()) if sub.size else 0.0,
            "substeps_max": int(sub.max()) if sub.size else 0,
            "scenes": per_scene}


def write_dummy_dataset(path: str | Path, scenes: list[Scene], scenes_per_shard: int = 2,
                        name: str = "dummy", compression: str = "gzip") -> Dataset:
    """Simulate the given (small) scenes with the real solver into a real dataset at `path`.

    Scene k of the list becomes scene index k (its `index` field is set to k), so later
    stages' tests can build datasets from hand-picked scenes. Serial; unstable scenes are
    rejected exactly as in `swatch generate`.
    """
    if not scenes:
        raise ValueError("write_dummy_dataset needs at least one scene")
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    seed = scenes[0].seed
    config = load_config({"name": name, "seed": seed, "n_scenes": len(scenes),
                          "scenes_per_shard": scenes_per_shard, "compression": compression})
    scenes = [s.replace(index=k) for k, s in enumerate(scenes)]
    records = [build_shard(path, config, sh, [scenes[i] for i in config.shard_range(sh)])
               for sh in range(config.n_shards)]
    meta = dataset_meta(config, records)
    meta["source"] = "write_dummy_dataset"
    write_json_atomic(path / META_NAME, meta)
    return Dataset(path)


# ---------------------------------------------------------------------------- reading
def _read_scene_group(g: h5py.Group, index: int) -> SceneData:
    scene = Scene.from_json(g.attrs["scene_json"])
    return SceneData(index=index, scene=scene, x=g["x"][()], v=g["v"][()],
                     a_pre=g["a_pre"][()], rest=g["rest"][()],
                     pinned=np.asarray(g["pinned"][()], dtype=bool),
                     gt_max_stretch=float(g.attrs.get("gt_max_stretch", np.nan)))


class Dataset:
    """A generated dataset directory: metadata, config, shard list, scene reader, verifier."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        meta_path = self.path / META_NAME
        try:
            self.meta: dict = json.loads(meta_path.read_text())
        except FileNotFoundError:
            raise DatasetError(f"{meta_path}: not found (not a dataset, or its generation "
                               f"has not finished: rerun `swatch generate` to resume)") from None
        except ValueError as e:
            raise DatasetError(f"{meta_path}: not valid JSON: {e}") from None
        if not isinstance(self.meta, dict):
            raise DatasetError(f"{meta_path}: not a dataset record (a JSON object expected, "
                               f"got {type(self.meta).__name__})")
        if self.meta.get("format_version") != FORMAT_VERSION:
            raise DatasetError(f"{meta_path}: format_version {self.meta.get('format_version')!r}"
                               f" is not the supported {FORMAT_VERSION}")
        try:
            self.config: DatasetConfig = load_config(self.meta["config"])
            self.shards: list[ShardInfo] = [
                ShardInfo(str(s["name"]), int(s["first"]), int(s["stop"]), str(s["sha256"]),
                          tuple(int(i) for i in s["scenes"]), int(s.get("size", 0)),
                          tuple(s.get("rejected", ()))) for s in self.meta["shards"]]
            self.rejected: dict[int, str] = {int(r["index"]): str(r["reason"])
                                             for r in self.meta.get("rejected", [])}
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            what = f"missing key {e}" if isinstance(e, KeyError) else str(e)
            raise DatasetError(f"{meta_path}: malformed dataset record ({what}); `swatch "
                               "generate CONFIG --out DIR` rewrites it from the shards' "
                               "sidecars") from None
        self.scene_indices: list[int] = sorted(i for s in self.shards for i in s.scenes)
        self._accepted = set(self.scene_indices)

    def __len__(self) -> int:
        return len(self.scene_indices)

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r}: {len(self)} scenes in {len(self.shards)} shards)"

    def shard_of(self, index: int) -> ShardInfo:
        return self.shards[index // self.config.scenes_per_shard]

    def read_scene(self, index: int) -> SceneData:
        """Scene `index` (KeyError naming why if it was rejected or is out of range)."""
        if index not in self._accepted:
            if index in self.rejected:
                raise SceneNotFound(f"scene {index} was rejected: {self.rejected[index]}")
            raise SceneNotFound(f"scene {index} is not in {self.path} "
                                f"(0..{self.config.n_scenes - 1})")
        info = self.shard_of(index)
        with self._open(info) as f:
            return self._group(f, info, index)

    def _group(self, f: h5py.File, info: ShardInfo, index: int) -> SceneData:
        try:
            return _read_scene_group(f["scenes"][scene_key(index)], index)
        except (KeyError, TypeError, ValueError) as exc:  # a shard that lacks what it lists
            raise DatasetError(f"{self.path / info.name}: scene {index} cannot be read "
                               f"({exc}); check with `swatch verify {self.path}`") from exc

    def _open(self, info: ShardInfo) -> h5py.File:
        """Open a shard for reading; a damaged file is named with what to do about it."""
        path = self.path / info.name
        h5safe.refuse_link(path, "shard")  # before its size: that would be another file's
        try:
            size = path.stat().st_size
            if info.size and size != info.size:
                raise OSError(f"size {size} bytes, dataset.json records {info.size}")
            h5safe.check(path, "shard")  # a file this process did not write: a child reads it
            return h5py.File(path, "r")
        except h5safe.UnsafeFileError:
            raise
        except (OSError, KeyError) as exc:
            raise DatasetError(f"{path}: cannot be read ({exc}); check with `swatch verify "
                               f"{self.path}` and rerun `swatch generate` on the same config "
                               f"to redo the damaged shard") from exc

    def iter_shard(self, name: str) -> Iterator[SceneData]:
        """The accepted scenes of one shard, in index order (one open file)."""
        info = next((s for s in self.shards if s.name == name), None)
        if info is None:
            raise DatasetError(f"no shard {name!r} in {self.path}")
        with self._open(info) as f:
            for i in info.scenes:
                yield self._group(f, info, i)

    def __iter__(self) -> Iterator[SceneData]:
        for s in self.shards:
            yield from self.iter_shard(s.name)

    def verify(self, deep: bool = False, names: Iterable[str] | None = None) -> list[str]:
        """Problems found, one line per bad shard (empty when every shard is intact).

        Each shard must exist with the recorded size (else "missing" / "truncated") and
        sha256 (else "altered"). `deep` also opens it and checks its groups and shapes.
        """
        wanted = None if names is None else set(names)
        problems = []
        for info in self.shards:
            if wanted is not None and info.name not in wanted:
                continue
            p = verify_shard(self.path, info, self.config, deep=deep)
            if p:
                problems.append(p)
        return problems


def verify_shard(root: Path, info: ShardInfo, config: DatasetConfig, deep: bool = False
                 ) -> str | None:
    """One problem line for a shard, or None when it matches dataset.json."""
    path = Path(root) / info.name
    link = h5safe.link_problem(path)
    if link:  # refused, not followed: its size or bytes are another file's
        return (f"{info.name}: {link}, not a shard file (swatch never writes links: replace "
                "it with a copy of the file, or rerun `swatch generate` to redo the shard)")
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        return f"{info.name}: missing"
    if info.size and size < info.size:
        return f"{info.name}: truncated ({size} of {info.size} bytes)"
    if info.size and size > info.size:
        return f"{info.name}: altered (size {size}, expected {info.size} bytes)"
    digest = sha256_file(path)
    if digest != info.sha256:
        return f"{info.name}: altered (sha256 {digest[:12]}..., expected {info.sha256[:12]}...)"
    try:  # a crash or a link out of the file, in a child process, names the file
        h5safe.check(path, "shard")
    except h5safe.UnsafeFileError as e:
        return f"{info.name}: unsafe ({str(e).removeprefix(str(path) + ': ')})"
    if deep:
        try:
            with h5py.File(path, "r") as f:
                keys = sorted(f["scenes"].keys())
                want = [scene_key(i) for i in info.scenes]
                if keys != want:
                    return f"{info.name}: holds scenes {keys}, dataset.json lists {want}"
                for k in keys:
                    g = f["scenes"][k]
                    s = Scene.from_json(g.attrs["scene_json"])
                    shape = (s.n_frames, s.n_vertices, 3)
                    for n in ("x", "v", "a_pre"):
                        if g[n].shape != shape or g[n].dtype != np.float32:
                            return f"{info.name}: /scenes/{k}/{n} is {g[n].shape} " \
                                   f"{g[n].dtype}, expected {shape} float32"
                        g[n][()]
        except (OSError, KeyError, ValueError) as e:
            return f"{info.name}: unreadable ({e})"
    return None
