"""The rollout metrics of DESIGN "Rollout and metrics": one definition used everywhere.

- `rel_rmse`: RMS over free (unpinned) vertices of |x_pred - x_true|, divided by the cloth's
  rest width max((cols-1) h, (rows-1) h). Pinned vertices follow their script in every rollout,
  so counting them would only dilute the error.
- `stable_steps`: the number of steps before the first failing state, where a state fails if
  it holds a non-finite value, a spring is stretched beyond `stretch_bound` times its rest
  length, or rel_rmse > 0.5; the horizon if no state fails. The stretch bound is relative to
  the ground truth's own largest stretch (`max(3, 1.5 x gt)`) because soft cloths pinned at two
  corners stretch their corner springs past 3x in the physics itself.
- `cost`: CPU seconds (time.process_time, all threads of the process, run with one thread)
  per simulated second; `speedup = cost_physics / cost_model`.
- output frames: what a viewer sees, one state every 1/fps simulated seconds (`output_steps`,
  default 60 fps: every 16-17 steps at dt = 1 ms; fps 0 is every step). Every frame is judged
  (`frame_metrics`: the largest rel_rmse over the frames up to a step, RMSE in millimetres,
  the worst vertex), and `cost_output` charges what the model pays to show them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

# one definition, the factory's: the truth's own convergence is measured with it too
from swatch.factory.convergence import rel_rmse  # noqa: F401
from swatch.factory.scene import Scene

#: rel_rmse above this ends a rollout (DESIGN)
RMSE_LIMIT = 0.5
#: absolute floor of the stretch bound, in rest lengths (DESIGN)
STRETCH_FLOOR = 3.0
#: factor on the ground truth's own largest stretch (DESIGN)
STRETCH_FACTOR = 1.5

REASONS = ("nonfinite", "stretch", "rel_rmse")
#: the default output rate frames are judged and charged at (frames per simulated second)
OUTPUT_FPS = 60.0
#: the step of the "short" millimetre error (MeshGraphNets reports 1 and 50 steps)
MM_STEP = 50
#: horizons up to this keep the rel_rmse of every output frame in the record
FRAMES_KEPT_UP_TO = 10_000


def vertex_error(x_pred: np.ndarray, x_true: np.ndarray) -> np.ndarray:
    """Per-vertex distance to the ground truth (the VTK `error` field), metres."""
    d = np.asarray(x_pred, dtype=np.float64) - np.asarray(x_true, dtype=np.float64)
    return np.sqrt(np.sum(d * d, axis=-1))


def rel_rmse_and_max(x_pred: np.ndarray, x_true: np.ndarray, free: np.ndarray, width: float
                     ) -> tuple[float, float]:
    """(rel_rmse, the largest free-vertex distance in metres) of one state from one
    difference: the judge's per-step pair."""
    d = np.asarray(x_pred, dtype=np.float64)[free] - np.asarray(x_true, dtype=np.float64)[free]
    with np.errstate(over="ignore", invalid="ignore"):  # an exploded state: inf, a failure
        sq = np.sum(d * d, axis=-1)
    return float(np.sqrt(sq.mean()) / width), float(np.sqrt(sq.max()))


def output_steps(horizon: int, dt: float, fps: float) -> np.ndarray:
    """The steps (1..horizon) at which a viewer at `fps` frames per simulated second gets a
    frame: frame k is the state at step round(k / (fps dt)); fps 0 means every step."""
    if fps < 0 or not np.isfinite(fps):
        raise ValueError(f"fps must be >= 0 (0: every step), got {fps}")
    if fps == 0 or fps * dt >= 1:
        return np.arange(1, horizon + 1, dtype=np.int64)
    per = 1.0 / (fps * dt)
    k = np.arange(1, int(horizon / per) + 2)
    s = np.unique(np.rint(k * per).astype(np.int64))
    return s[(s >= 1) & (s <= horizon)]


def _at_or_before(steps: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Index of the last compared step at or before each of n (-1: none)."""
    return np.searchsorted(steps, n, side="right") - 1


def frame_metrics(steps: np.ndarray, rmse: np.ndarray, vmax: np.ndarray | None,
                  stable: int, horizon: int, dt: float, width: float, fps: float,
                  checkpoints: Sequence[int]) -> dict:
    """What a viewer at `fps` would judge: every output frame up to the stable steps.

    `steps`/`rmse`/`vmax`: the compared steps (increasing), rel_rmse and largest vertex error
    (m) there; a frame shows the last compared state at or before it (a method with a larger
    time step shows its latest state). Returns `rel_rmse_max_at` (per checkpoint: the largest
    rel_rmse over the frames up to it and the checkpoint itself; None past a failure) and `mm`:
    RMSE in millimetres after 1 step, `MM_STEP` steps and 1 simulated second, over the whole first
    horizon (RMS over its frames; None if the run stopped before), and the worst vertex;
    for horizons up to `FRAMES_KEPT_UP_TO`, `rel_rmse_frames` (the output frames' steps and
    rel_rmse up to the stable steps: the error a viewer saw, against time).
    """
    steps = np.asarray(steps, dtype=np.int64)
    rmse = np.asarray(rmse, dtype=np.float64)
    last = min(stable, horizon)
    frames = output_steps(horizon, dt, fps)
    frames = frames[frames <= last]
    idx = _at_or_before(steps, frames)
    idx = idx[idx >= 0]
    max_at: dict[str, float | None] = {}
    for c in checkpoints:
        if c > last:
            max_at[str(c)] = None
            continue
        k = _at_or_before(steps, np.append(frames[frames <= c], c))
        k = k[k >= 0]
        max_at[str(c)] = float(rmse[k].max()) if k.size else 0.0
    fr = rmse[idx]

    def mm_at(n: int) -> float | None:
        if n < 1 or n > last:
            return None
        k = _at_or_before(steps, np.array([n]))[0]
        return float(rmse[k] * width * 1e3) if k >= 0 else None

    full = stable >= horizon and fr.size
    mm = {"at_1": mm_at(1), "at_50": mm_at(MM_STEP), "at_1s": mm_at(int(round(1.0 / dt))),
          "rollout": float(np.sqrt(np.mean(fr * fr)) * width * 1e3) if full else None,
          "max_vertex": float(np.max(np.asarray(vmax)[idx]) * 1e3)
          if vmax is not None and idx.size else None}
    out = {"fps": float(fps), "rel_rmse_max_at": max_at, "mm": mm}
    if horizon <= FRAMES_KEPT_UP_TO:  # the series a viewer saw (error against time)
        out["rel_rmse_frames"] = {"steps": frames[: idx.size].tolist(), "values": fr.tolist()}
    return out


def stretch_bound(gt_max_stretch: float) -> float:
    """DESIGN's spring stretch bound: max(3, 1.5 x the ground truth's largest stretch)."""
    if not np.isfinite(gt_max_stretch) or gt_max_stretch <= 0:
        raise ValueError(f"ground-truth max stretch must be a positive number, got "
                         f"{gt_max_stretch}")
    return max(STRETCH_FLOOR, STRETCH_FACTOR * float(gt_max_stretch))


def failure(finite: bool, max_stretch: float, rmse: float, bound: float) -> str | None:
    """Why a state fails DESIGN's stability rules (checked in this order), or None."""
    if not finite or not np.isfinite(max_stretch) or not np.isfinite(rmse):
        return "nonfinite"
    if max_stretch > bound:
        return "stretch"
    if rmse > RMSE_LIMIT:
        return "rel_rmse"
    return None


def stable_steps(finite: Sequence[bool], max_stretch: Sequence[float], rmse: Sequence[float],
                 bound: float) -> tuple[int, str | None]:
    """(stable steps, reason) from per-step records of the states after steps 1..N.

    Index n-1 of each sequence describes the state after step n. The result is the number of
    leading states that pass, i.e. the step count before the first failing state.
    """
    n = len(finite)
    if not (len(max_stretch) == len(rmse) == n):
        raise ValueError("finite, max_stretch and rmse must have one entry per step")
    for k in range(n):
        why = failure(bool(finite[k]), float(max_stretch[k]), float(rmse[k]), bound)
        if why is not None:
            return k, why
    return n, None


def cost_per_sim_second(cpu_seconds: float, n_steps: int, dt: float) -> float:
    """CPU seconds spent per simulated second."""
    if n_steps <= 0:
        return float("nan")
    return float(cpu_seconds) / (n_steps * dt)


def physics_cost(scene: Scene, n_steps: int = 2000, repeats: int = 3) -> float:
    """The reference: CPU s per simulated s of the compiled solver on this scene at its dt.

    Runs the solver's whole-scene loop (`factory.solver.simulate`, saving only the ends) from
    the scene's initial state; best of `repeats` after a warm-up, so JIT compilation and
    one-off noise are excluded. Scenes that go unstable within n_steps raise SolverError.
    """
    from swatch.factory.solver import simulate

    # a timing run: soft cloths may pass the solver's data-rejection stretch bound; go on
    sc = scene.replace(n_steps=int(n_steps), save_every=int(n_steps), max_stretch=1e9)
    simulate(sc.replace(n_steps=2, save_every=2))  # compile / warm caches
    best = float("inf")
    for _ in range(max(1, repeats)):
        t0 = time.process_time()
        simulate(sc)
        best = min(best, time.process_time() - t0)
    return cost_per_sim_second(best, n_steps, scene.dt)


def _stats(vals: list[float]) -> dict:
    a = np.asarray([v for v in vals if v is not None and np.isfinite(v)], dtype=np.float64)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "median": float(np.median(a)), "mean": float(a.mean()),
            "min": float(a.min()), "max": float(a.max())}


def summarize(per_scene: list[dict]) -> dict:
    """Medians / means / extremes over scenes of each scalar metric in the per-scene records."""
    keys = ["stable_steps", "rel_rmse_final", "cost", "speedup"]
    extra = sorted({k for r in per_scene for k in r.get("rel_rmse_at", {})}, key=int)
    out = {k: _stats([r.get(k) for r in per_scene]) for k in keys}
    out["rel_rmse_at"] = {k: _stats([r.get("rel_rmse_at", {}).get(k) for r in per_scene])
                          for k in extra}
    out["n_scenes"] = len(per_scene)
    out["n_full_horizon"] = int(sum(r.get("stop_reason") is None for r in per_scene))
    return out
