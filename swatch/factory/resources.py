"""What a dataset config will cost, known before any compute: memory, disk and work.

Memory per scene, from the config's ranges alone (the largest scene they allow: `grid.rows` x
`grid.cols` vertices, `time.n_steps // time.save_every + 1` saved frames), so a config that
cannot fit is refused before a single scene is sampled. While a scene is simulated and written
a rank holds: `x`, `v`, `a_pre` of every saved frame in float64 (72 bytes per frame-vertex),
one float32 copy for HDF5 at a time (12), the shard's in-memory HDF5 image (at most the raw
float32 size, 36, per scene of the shard, twice while it is copied out), and the solver's
per-vertex state and scratch (about 300 bytes per vertex). The measured peak (tracemalloc over
`build_shard`) stays within this bound: tests/test_reliability.py checks it.

Disk and work, from every sampled scene: raw float32 bytes of the three arrays times the
filter's measured ratio (shuffle + gzip level 1 stores about 81% of the raw bytes of train.toml
scenes, lzf 86%, none 100%), and vertex-substeps `rows * cols * n_steps * substeps`, the
solver's unit of work (4-6e6 per second per rank measured here on train.toml and tiny.toml),
counted once more per solve the truth-convergence check adds (`solves_per_scene`); the time
estimate counts a self-colliding scene's work `SELF_COLLISION_COST` times.
"""

from __future__ import annotations

from dataclasses import dataclass

from swatch.core.errors import CollectiveError, human_bytes
from swatch.core.resources import MemoryLimit
from swatch.factory.config import ConfigError, DatasetConfig

#: working bytes per (saved frame x vertex) of the scene being simulated: float64 x, v, a_pre
#: and one float32 copy
BYTES_PER_FRAME_VERTEX = 72 + 12
#: ... and per (saved frame x vertex) of every scene of its shard: the in-memory HDF5 image
#: (raw float32 at most) and its copy when it is written out
IMAGE_BYTES_PER_FRAME_VERTEX = 2 * 36
#: working bytes per vertex that do not scale with frames (solver state, scratch, pins)
BYTES_PER_VERTEX = 320
#: fixed overhead of a scene (attributes, JSON, HDF5 object headers)
BYTES_PER_SCENE = 64 << 10
#: stored bytes / raw float32 bytes of x, v, a_pre by filter (measured on train.toml scenes)
FILTER_RATIO = {"gzip": 0.81, "lzf": 0.86, "none": 1.0}
#: planning figure for the time estimate: vertex-substeps per second per rank (measured 4-6e6)
VERTEX_SUBSTEPS_PER_SECOND = 5e6
#: a self-colliding scene's cost per vertex-substep over a collision-free one's, for the time
#: estimate: measured 2.0x (a hanging cloth: the broad phase) to 5.3x (a cloth folding onto
#: itself) by `swatch bench solver`, 2.7x and 3.5x for whole heldout.toml / train.toml sets
SELF_COLLISION_COST = 3.0
#: bytes each scene costs rank 0 and the records (sidecars, dataset.json) whatever its size
RECORD_BYTES = 2048
#: the keys that set a scene's size, named by every refusal
SIZE_KEYS = ("grid.rows", "grid.cols", "time.n_steps", "time.save_every")


class ResourceError(ConfigError, CollectiveError):
    """A config (or options) would need more memory than allowed; names the keys to change."""


def scene_memory(rows: int, cols: int, n_frames: int, per_shard: int = 1) -> int:
    """Working bytes of one scene with `n_frames` saved frames of `rows x cols` vertices, in a
    shard of `per_shard` scenes of that size at most."""
    v = int(rows) * int(cols)
    fv = int(n_frames) * v
    return (BYTES_PER_FRAME_VERTEX * fv + IMAGE_BYTES_PER_FRAME_VERTEX * fv * int(per_shard)
            + BYTES_PER_VERTEX * v + BYTES_PER_SCENE)


@dataclass(frozen=True)
class WorstScene:
    """The largest scene a config's ranges allow."""

    rows: int
    cols: int
    n_steps: int
    save_every: int
    per_shard: int = 1

    @property
    def n_frames(self) -> int:
        return self.n_steps // self.save_every + 1

    @property
    def memory(self) -> int:
        return scene_memory(self.rows, self.cols, self.n_frames, self.per_shard)


def worst_scene(cfg: DatasetConfig) -> WorstScene:
    g, t = cfg.grid, cfg.time
    n_steps = int(t.n_steps.hi)
    return WorstScene(int(g.rows.hi), int(g.cols.hi), n_steps,
                      min(int(t.save_every.lo), n_steps), min(cfg.scenes_per_shard, cfg.n_scenes))


def check_scene_memory(cfg: DatasetConfig, limit: MemoryLimit) -> WorstScene:
    """Refuse (ResourceError naming the size keys) a config whose largest scene, or whose
    records, would not fit in `limit`; return the largest scene."""
    w = worst_scene(cfg)
    if w.memory > limit.bytes:
        raise ResourceError(
            f"{', '.join(SIZE_KEYS)}: the largest scene this config allows ({w.rows} x "
            f"{w.cols} vertices, {w.n_frames} saved frames = time.n_steps {w.n_steps} / "
            f"time.save_every {w.save_every} + 1; {w.per_shard} per shard) needs about "
            f"{human_bytes(w.memory)} of working memory, more than the limit of {limit}: "
            f"lower grid.rows, grid.cols or time.n_steps, or raise time.save_every (or lower "
            f"scenes_per_shard)")
    records = RECORD_BYTES * cfg.n_scenes
    if records > limit.bytes:
        raise ResourceError(
            f"n_scenes: {cfg.n_scenes} scenes need about {human_bytes(records)} for their "
            f"records alone, more than the limit of {limit}: split the dataset into several "
            "configs (another seed or name each)")
    return w


@dataclass(frozen=True)
class DatasetPlan:
    """Estimates for a whole dataset from its sampled scenes."""

    n_scenes: int
    raw_bytes: int
    disk_bytes: int
    vertex_substeps: int
    largest_memory: int
    #: per shard: vertex-substeps, self-colliding scenes' weighted (the handout order's cost)
    shard_cost: tuple[int, ...]
    #: scenes with self-collision (their work counts `SELF_COLLISION_COST` times)
    self_colliding: int = 0

    @property
    def seconds_one_rank(self) -> float:
        return sum(self.shard_cost) / VERTEX_SUBSTEPS_PER_SECOND

    def describe(self, compression: str, ranks: int) -> str:
        """The line rank 0 prints before generating."""
        t = self.seconds_one_rank / max(ranks, 1)
        return (f"estimate: {self.n_scenes} scenes, about {human_bytes(self.disk_bytes)} on "
                f"disk ({compression}; {human_bytes(self.raw_bytes)} raw), "
                f"{self.vertex_substeps:.3g} vertex-substeps ({_duration(t)} on "
                f"{ranks} rank(s) at {VERTEX_SUBSTEPS_PER_SECOND:.0e}/s each"
                + (f", self-collision counted {SELF_COLLISION_COST:g}x" if self.self_colliding
                   else "") + "), largest scene "
                f"{human_bytes(self.largest_memory)} of working memory")


def _duration(s: float) -> str:
    if s < 1:
        return "under 1 s"
    if s < 90:
        return f"about {s:.0f} s"
    if s < 5400:
        return f"about {s / 60:.0f} min"
    return f"about {s / 3600:.1f} h"


def scene_raw_bytes(rows: int, cols: int, n_frames: int) -> int:
    """Raw bytes of a stored scene: x, v, a_pre float32 plus rest (float32) and pinned."""
    v = rows * cols
    return 36 * n_frames * v + 13 * v


def solves_per_scene(cfg: DatasetConfig) -> int:
    """Solves of a scene's substeps the work estimate counts: the truth itself, and twice
    its substeps for the convergence check (`time.substeps = "auto"`: the stability rule's
    substeps once more, at least; each doubling it needs adds more)."""
    auto = cfg.time.substeps == "auto"
    return 1 + (2 if cfg.convergence.check or auto else 0) + (1 if auto else 0)


def plan(cfg: DatasetConfig, scenes) -> DatasetPlan:
    """Estimates over the dataset's sampled `scenes` (a list in index order)."""
    ratio = FILTER_RATIO.get(cfg.compression, 1.0)
    solves = solves_per_scene(cfg)
    raw = disk = work = largest = selfc = 0
    cost = [0] * cfg.n_shards
    for s in scenes:
        r = scene_raw_bytes(s.rows, s.cols, s.n_frames)
        raw += r
        disk += int(ratio * 36 * s.n_frames * s.n_vertices) + 13 * s.n_vertices + 8192
        w = s.rows * s.cols * s.n_steps * s.substeps * solves
        work += w
        cost[cfg.shard_of(s.index)] += int(w * SELF_COLLISION_COST) if s.self_collision else w
        selfc += bool(s.self_collision)
        largest = max(largest, scene_memory(s.rows, s.cols, s.n_frames,
                                            min(cfg.scenes_per_shard, cfg.n_scenes)))
    return DatasetPlan(len(scenes), raw, disk, work, largest, tuple(cost), selfc)
