"""Measurements of the subspace model against the physics baselines (docs/subspace.md).

    python jobs/subspace.py evaluate --heldout DIR --model NAME=DIR ... --out OUT/eval-32
    python jobs/subspace.py stability --heldout DIR --model DIR --steps 100000 --out F.json
    python jobs/subspace.py long --heldout DIR --model DIR --scene I --hours 10 --out F.json
    python jobs/subspace.py table OUT/eval-32 [--json]

`evaluate` measures, on every held-out scene, side by side in one process on one thread:

- `physics`: the reference, the compiled solver at the scene's dt and substeps
  (`rollout.metrics.physics_cost`, best of 3 over 2,000 steps);
- `physics-dt:F`: the same cloth with F times the solver's substep (fewer substeps per dt,
  down to one; F = substeps / fewer), run unvalidated until it goes unstable;
- `physics-coarse:N`: an N x N grid spanning the same sheet (spacing scaled, vertex mass and
  wind drag scaled by the area, stiffness and damping kept: the same sheet tension), its own
  stable substeps, upsampled bilinearly to the full grid for the error;
- each model: `rollout.engine.rollout` beside the truth (rel_rmse at 100 and 1,000 steps,
  stable steps) and `rollout.subspace.time_model` (cost measured like the physics': the
  model's own loop over 20,000 steps, best of 3; and at a 60 fps decode rate).

Each scene's record is written atomically to OUT/scene_NNNNNN.json and a rerun only computes
the (scene, method) pairs missing, so it resumes after a kill and takes added models.
This `evaluate` predates `swatch evaluate` and keeps its own coarse-grid rule (stiffness kept,
bending not rescaled, unlike `rollout.baselines`); the committed numbers come from `swatch
evaluate` (jobs/subspace.sh), which this script's `stability` and `long` runs complement.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def _one_thread() -> None:
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(1)
    threadpool_limits(1)


# ---------------------------------------------------------------------- physics baselines
def run_unvalidated(scene, n_steps: int, save_every: int):
    """`factory.solver.simulate` without `Scene.validate` (a larger substep than the stable
    one is the point of the dt baseline): (status, step reached, frames (F, V, 3))."""
    from factory import solver

    sc = scene.replace(n_steps=n_steps, save_every=save_every)
    ph = solver.Physics(sc, validate=False)
    R, C = sc.rows, sc.cols
    x0, v0 = ph.initial_state()
    X, V = solver.to_soa(x0, R, C), solver.to_soa(v0, R, C)
    nf = sc.n_frames
    OX = np.zeros((nf, 3, R, C))
    OV = np.zeros((nf, 3, R, C))
    OA = np.zeros((nf, 3, R, C))
    st = np.zeros(solver.N_STRAIN_STATS)
    status, step, _, _ = solver._run(ph.P, X, V, ph.X0, ph.pr, ph.pc, ph.free2d, sc.n_steps,
                                     sc.save_every, OX, OV, OA, st)
    return int(status), int(step), solver.from_soa(OX)


def time_unvalidated(scene, n_steps: int = 2000, repeats: int = 3) -> float:
    """CPU s per simulated s of the compiled loop (as `metrics.physics_cost`), unvalidated."""
    sc = scene.replace(max_stretch=1e9)
    run_unvalidated(sc, 2, 2)
    best = math.inf
    for _ in range(repeats):
        t0 = time.process_time()
        run_unvalidated(sc, n_steps, n_steps)
        best = min(best, time.process_time() - t0)
    return best / (n_steps * scene.dt)


def coarse_scene(scene, n: int):
    """The same sheet on an n x n grid: spacing scaled to span it, vertex mass and wind drag
    scaled by the vertex area, stiffness and damping kept (a grid spring's force per unit
    width, k x strain, does not depend on the spacing), its own stable substeps."""
    f = (scene.cols - 1) / (n - 1)
    sc = scene.replace(rows=n, cols=n, spacing=scene.spacing * f, mass=scene.mass * f * f,
                       wind_drag=scene.wind_drag * f * f, substeps=1)
    return sc.replace(substeps=sc.min_substeps()).validate()


def upsample_matrix(rows: int, cols: int, n: int) -> np.ndarray:
    """Bilinear weights `(rows cols, n n)` from an n x n grid to the full one (same sheet)."""
    W = np.zeros((rows * cols, n * n))
    for r in range(rows):
        a = r * (n - 1) / (rows - 1)
        r0 = min(int(a), n - 2)
        fr = a - r0
        for c in range(cols):
            b = c * (n - 1) / (cols - 1)
            c0 = min(int(b), n - 2)
            fc = b - c0
            i = r * cols + c
            W[i, r0 * n + c0] += (1 - fr) * (1 - fc)
            W[i, r0 * n + c0 + 1] += (1 - fr) * fc
            W[i, (r0 + 1) * n + c0] += fr * (1 - fc)
            W[i, (r0 + 1) * n + c0 + 1] += fr * fc
    return W


def physics_baselines(scene, truth: dict, coarse: list[int]) -> dict:
    """Every physics baseline of one scene: cost, and rel_rmse at 100 / 1,000 steps."""
    from factory.cloth import pinned_mask
    from rollout import metrics

    free = ~pinned_mask(scene)
    out = {}
    failed = None
    for s_new in range(scene.substeps - 1, 0, -1):
        F = scene.substeps / s_new
        rec = {"substeps": s_new, "dt_factor": F, "stable": False}
        out[f"physics-dt:{F:.3g}"] = rec
        if failed is not None:  # an even larger substep: not run
            rec["not_run"] = f"the substep of physics-dt:{failed:.3g} already failed"
            continue
        sc = scene.replace(substeps=s_new, max_stretch=1e9)
        t0 = time.process_time()
        status, step, X = run_unvalidated(sc, 1000, 100)
        cpu = time.process_time() - t0
        if not (status == 0 and np.isfinite(X).all()):
            rec["unstable_at_step"] = step
            failed = F
            continue
        err = [metrics.rel_rmse(X[f], truth["x"][f], free, scene.width) for f in (1, 10)]
        rec.update(rel_rmse_100=err[0], rel_rmse_1000=err[1], stable=bool(
            err[1] < metrics.RMSE_LIMIT))
        # a baseline that can be the cheapest one of a model's error is timed as the
        # reference is (best of 3 over 2,000 steps); a grossly wrong one (the strain limit
        # sweeping at its cap every substep) from its single 1,000-step run
        rec["cost"] = (time_unvalidated(sc) if err[1] <= 0.05
                       else cpu / (1000 * scene.dt))
        if err[1] > metrics.RMSE_LIMIT:
            failed = F
    for n in coarse:
        sc = coarse_scene(scene, n)
        status, step, X = run_unvalidated(sc.replace(max_stretch=1e9), 1000, 100)
        rec = {"grid": n, "substeps": sc.substeps, "stable": status == 0}
        if status == 0:
            W = upsample_matrix(scene.rows, scene.cols, n)
            err = [metrics.rel_rmse(W @ X[f], truth["x"][f], free, scene.width)
                   for f in (1, 10)]
            rec.update(rel_rmse_100=err[0], rel_rmse_1000=err[1],
                       cost=metrics.physics_cost(sc))
        out[f"physics-coarse:{n}"] = rec
    return out


def model_record(model, sd, steps: int) -> dict:
    from rollout.engine import rollout
    from rollout.subspace import time_model

    r = rollout(model, sd, n_steps=steps, keep_frames=False)
    t = time_model(model, sd)
    return {"stable_steps": r.stable_steps, "stop_reason": r.stop_reason,
            "rel_rmse_100": r.rel_rmse_at(100), "rel_rmse_1000": r.rel_rmse_at(1000),
            "rollout_cost": r.cost, "cost": t["cost"], "cost_60fps": t["cost_60fps"],
            "eval_us": t["eval_us"], "frame_decode_us": t["frame_decode_us"],
            "capacity": model.meta.get("capacity")}


def cmd_evaluate(args) -> int:
    from factory.shards import Dataset
    from factory.solver import simulate
    from rollout import metrics
    from rollout.models import load_rollout_model
    from swatch.atomic import write_json_atomic

    _one_thread()
    ds = Dataset(args.heldout)
    models = dict(m.split("=", 1) for m in args.model)
    loaded = {name: load_rollout_model(path) for name, path in models.items()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scenes = ds.scene_indices[:args.scenes] if args.scenes else ds.scene_indices
    for i in scenes:
        f = out / f"scene_{i:06d}.json"
        rec = json.loads(f.read_text()) if f.is_file() else {"scene": i, "methods": {}}
        sd = ds.read_scene(i)
        sc = sd.scene
        todo_phys = "physics" not in rec["methods"]
        todo = [n for n in loaded if n not in rec["methods"]]
        if not todo_phys and not todo:
            continue
        t0 = time.perf_counter()
        if todo_phys:
            tr = simulate(sc.replace(n_steps=1000, save_every=100))
            rec["substeps"] = sc.substeps
            rec["methods"]["physics"] = {"cost": metrics.physics_cost(sc), "rel_rmse_1000": 0.0,
                                         "rel_rmse_100": 0.0, "stable": True}
            rec["methods"].update(physics_baselines(sc, {"x": tr.x}, args.coarse))
        for name in todo:
            rec["methods"][name] = model_record(loaded[name], sd, args.steps)
            rec["methods"][name]["model_dir"] = models[name]
        write_json_atomic(f, rec)
        m = rec["methods"]
        print(f"scene {i}: " + ", ".join(
            f"{n} {v.get('rel_rmse_1000') if v.get('rel_rmse_1000') is not None else '-'!s:.6}"
            f"@{m['physics']['cost'] / v['cost'] if v.get('cost') else 0:.3g}x"
            for n, v in m.items()) + f" ({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


# ---------------------------------------------------------------------- summary
def summarise(out: Path) -> dict:
    """Per method: medians over scenes; per model: speedup over the reference and the ratio
    to the cheapest physics baseline of equal or lower error, scene by scene."""
    recs = [json.loads(p.read_text()) for p in sorted(out.glob("scene_*.json"))]
    methods = sorted({m for r in recs for m in r["methods"]})
    summary = {"scenes": len(recs), "methods": {}}
    for name in methods:
        rows = [r["methods"][name] for r in recs if name in r["methods"]]
        stable = [x for x in rows if x.get("stable", x.get("stop_reason") is None)
                  and x.get("rel_rmse_1000") is not None]
        err = [x["rel_rmse_1000"] for x in stable]
        cost = [x["cost"] for x in stable if x.get("cost")]
        speed = [r["methods"]["physics"]["cost"] / r["methods"][name]["cost"] for r in recs
                 if r["methods"].get(name, {}).get("cost")]
        s = {"n": len(rows), "stable": len(stable),
             "rel_rmse_1000_median": float(np.median(err)) if err else None,
             "rel_rmse_1000_max": float(np.max(err)) if err else None,
             "speedup_median": float(np.median(speed)) if speed else None,
             "speedup_min": float(np.min(speed)) if speed else None,
             "cost_median": float(np.median(cost)) if cost else None}
        if rows and "cost_60fps" in rows[0]:
            sp60 = [r["methods"]["physics"]["cost"] / r["methods"][name]["cost_60fps"]
                    for r in recs if name in r["methods"]]
            s["speedup_60fps_median"] = float(np.median(sp60))
            s["speedup_60fps_min"] = float(np.min(sp60))
            vs, within = [], 0
            for r in recs:
                me = r["methods"].get(name)
                if me is None or me.get("rel_rmse_1000") is None:
                    continue
                within += me["rel_rmse_1000"] <= 0.01
                rivals = [v["cost"] for k, v in r["methods"].items() if k.startswith("physics")
                          and v.get("stable") and v.get("cost")
                          and v["rel_rmse_1000"] <= me["rel_rmse_1000"]]
                vs.append(min(rivals) / me["cost"])
            s["vs_cheapest_physics_median"] = float(np.median(vs)) if vs else None
            s["vs_cheapest_physics_min"] = float(np.min(vs)) if vs else None
            s["scenes_within_1pct"] = int(within)
            s["capacity"] = rows[0].get("capacity")
        summary["methods"][name] = s
    return summary


def cmd_table(args) -> int:
    s = summarise(Path(args.out))
    if args.json:
        print(json.dumps(s, indent=1))
        return 0
    print(f"{s['scenes']} held-out scenes")
    print("| method | stable | rel_rmse@1k median (max) | <=1% | speedup median (min) | "
          "60 fps | vs cheapest physics <= error, median (min) |")
    print("|---|---|---|---|---|---|---|")
    for n, m in s["methods"].items():
        def f(v, p=3):
            return "-" if v is None else f"{v:.{p}g}"
        e = ("-" if m["rel_rmse_1000_median"] is None else
             f"{100 * m['rel_rmse_1000_median']:.2f}% ({100 * m['rel_rmse_1000_max']:.2f}%)")
        print(f"| {n} | {m['stable']}/{m['n']} | {e} | {m.get('scenes_within_1pct', '-')} | "
              f"{f(m['speedup_median'])}x ({f(m['speedup_min'])}x) | "
              f"{f(m.get('speedup_60fps_median'))}x | "
              f"{f(m.get('vs_cheapest_physics_median'))}x "
              f"({f(m.get('vs_cheapest_physics_min'))}x) |")
    return 0


# ---------------------------------------------------------------------- stability
def cmd_stability(args) -> int:
    """`steps` steps on every held-out scene beside the truth (metrics.stable_steps)."""
    from factory.shards import Dataset
    from rollout.engine import rollout
    from rollout.models import load_rollout_model
    from swatch.atomic import write_json_atomic

    _one_thread()
    ds = Dataset(args.heldout)
    model = load_rollout_model(args.model)
    out = Path(args.out)
    res = json.loads(out.read_text()) if out.is_file() else {"model": args.model,
                                                              "steps": args.steps, "scenes": {}}
    if (res.get("model"), res.get("steps")) != (args.model, args.steps):
        raise SystemExit(f"{out}: holds {res.get('steps')} steps of {res.get('model')}, not "
                         f"{args.steps} of {args.model}: choose another --out")
    for i in ds.scene_indices[:args.scenes] if args.scenes else ds.scene_indices:
        if str(i) in res["scenes"]:
            continue
        t0 = time.perf_counter()
        r = rollout(model, ds.read_scene(i), n_steps=args.steps, keep_frames=False)
        res["scenes"][str(i)] = {
            "stable_steps": r.stable_steps, "stop_reason": r.stop_reason,
            "rel_rmse_max": float(np.nanmax(r.rmse[:r.stable_steps])) if r.stable_steps else None,
            "rel_rmse_last": float(r.rmse[r.stable_steps - 1]) if r.stable_steps else None,
            "max_stretch": float(np.nanmax(r.stretch[:r.stable_steps])) if r.stable_steps
            else None, "stretch_bound": r.stretch_bound}
        write_json_atomic(out, res)
        print(f"scene {i}: stable {r.stable_steps}/{args.steps} ({r.stop_reason or 'ok'}), "
              f"max rel_rmse {res['scenes'][str(i)]['rel_rmse_max']:.3g}, max stretch "
              f"{res['scenes'][str(i)]['max_stretch']:.4g} ({time.perf_counter() - t0:.0f} s)",
              flush=True)
    st = [v["stable_steps"] for v in res["scenes"].values()]
    print(f"{sum(s == args.steps for s in st)}/{len(st)} scenes stable for {args.steps} steps")
    return 0


def cmd_long(args) -> int:
    """Ten simulated hours (by default) on one scene without the truth (stability_run), the
    energy bound from the physics' own range over `--truth-steps`."""
    from factory.shards import Dataset
    from rollout.models import load_rollout_model
    from rollout.subspace import stability_run, truth_energy
    from swatch.atomic import write_json_atomic

    _one_thread()
    ds = Dataset(args.heldout)
    model = load_rollout_model(args.model)
    sd = ds.read_scene(args.scene)
    ref = truth_energy(sd.scene, args.truth_steps)
    span = ref["max"] - ref["min"]
    bound = (ref["min"] - span, ref["max"] + span)
    n = int(round(args.hours * 3600 / sd.scene.dt))
    t0 = time.perf_counter()

    def progress(step):
        print(f"  {step * sd.scene.dt / 3600:.2f} h simulated, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)

    res = stability_run(model, sd, n, energy_every=1000, energy_bound=bound, progress=progress)
    res.update(model=args.model, hours=args.hours, truth_energy=ref,
               wall_seconds=time.perf_counter() - t0)
    write_json_atomic(Path(args.out), res)
    print(f"scene {args.scene}: {res['steps']}/{n} steps ({res['stop_reason'] or 'ok'}), max "
          f"stretch {res['max_stretch']:.4g} (bound {res['stretch_bound']:.3g}), energy "
          f"[{res['energy']['min']:.4g}, {res['energy']['max']:.4g}] J within "
          f"[{bound[0]:.4g}, {bound[1]:.4g}], model {res['model_cpu_seconds']:.1f} CPU s")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="jobs/subspace.py", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("evaluate")
    e.add_argument("--heldout", required=True)
    e.add_argument("--model", action="append", default=[], metavar="NAME=DIR")
    e.add_argument("--out", required=True)
    e.add_argument("--steps", type=int, default=1000)
    e.add_argument("--scenes", type=int, default=0, help="first N scenes only")
    e.add_argument("--coarse", type=int, nargs="+", default=[16, 11, 8])
    t = sub.add_parser("table")
    t.add_argument("out")
    t.add_argument("--json", action="store_true")
    s = sub.add_parser("stability")
    s.add_argument("--heldout", required=True)
    s.add_argument("--model", required=True)
    s.add_argument("--steps", type=int, default=100000)
    s.add_argument("--scenes", type=int, default=0)
    s.add_argument("--out", required=True)
    lg = sub.add_parser("long")
    lg.add_argument("--heldout", required=True)
    lg.add_argument("--model", required=True)
    lg.add_argument("--scene", type=int, default=0)
    lg.add_argument("--hours", type=float, default=10.0)
    lg.add_argument("--truth-steps", type=int, default=20000)
    lg.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    return {"evaluate": cmd_evaluate, "table": cmd_table, "stability": cmd_stability,
            "long": cmd_long}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
