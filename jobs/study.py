"""Reproduce the study's findings as one experiment: a table of stable_steps and rel_rmse.

    python jobs/study.py --out /tmp/study [--train 8] [--epochs 10] [--long 100000]

Builds a training dataset (cloths 8-14 a side, stiffness 500/200/50 +-30%, m = 0.01, damping
0.5-2, dt = 0.001, two corners pinned) and a held-out dataset of cloth sizes absent from
training, runs the feature passes, trains every variant, rolls each out on every held-out scene
for `--steps` (1000) steps and, for rows stable over all of them, for `--long` steps. Rows:

  sentinel vs virtual edges (MLP, study-k3b3 / study-sentinel), a_post vs a_pre (MLP),
  k-NN k=1 vs k=5, forest vs MLP, MLP with two boundary layers, MLP with noise injection,
  MLP after DAgger rounds, the conservative spring law (with and without material input),
  and the physics itself as the reference.

Prints a Markdown table and writes OUT/study.json (every per-scene record). Serial; every
number comes from this run (nothing is hard-coded). Reruns reuse datasets, features and models.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from factory.scene import Scene  # noqa: E402


def make_scenes(n: int, sizes: list[tuple[int, int]], seed: int, n_steps: int) -> list[Scene]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        rows, cols = sizes[i % len(sizes)]
        u = rng.uniform(0.7, 1.3, 3)
        out.append(Scene(rows=rows, cols=cols, spacing=0.025, mass=0.01,
                         k_struct=500.0 * u[0], k_shear=200.0 * u[1], k_bend=50.0 * u[2],
                         damping=float(rng.uniform(0.5, 2.0)), pin="two_corners",
                         perturbation=float(rng.uniform(0.0, 0.3)), n_steps=n_steps,
                         save_every=10, seed=seed, index=i))
    return out


def datasets(out: Path, n_train: int, n_test: int):
    from factory.shards import Dataset, write_dummy_dataset

    train_sizes = [(8, 8), (10, 12), (12, 10), (14, 14), (8, 14), (12, 12), (14, 8), (10, 10)]
    test_sizes = [(9, 17), (15, 15), (18, 11), (13, 19)]
    dsets = {}
    for name, n, sizes, seed in (("train", n_train, train_sizes, 1),
                                 ("test", n_test, test_sizes, 2)):
        p = out / f"data-{name}"
        if not (p / "dataset.json").is_file():
            write_dummy_dataset(p, make_scenes(n, sizes, seed, 1000), scenes_per_shard=4)
        dsets[name] = Dataset(p)
    return dsets


def features(out: Path, ds, set_name: str, target: str) -> Path:
    from learn.dataset import run_pass
    from swatch.mpi import world

    p = out / f"feats-{set_name}-{target}"
    if not (p / "features.json").is_file():
        run_pass(ds.path, p, world(), set_name=set_name, target=target,
                 split_fractions={"train": 1.0, "val": 0.0, "test": 0.0})
    return p


def train(out: Path, name: str, feats: Path, kind: str, params: dict, **kw) -> Path:
    from learn.train import train_model

    p = out / f"model-{name}"
    if not (p / "model.json").is_file():
        train_model(feats, kind, params, p, None, log=lambda *a: None, **kw)
    return p


def evaluate(model, test_ds, steps: int, long: int, layers: int = 0) -> dict:
    from rollout.engine import rollout
    from rollout.metrics import physics_cost

    recs = []
    for i in test_ds.scene_indices:
        sd = test_ds.read_scene(i)
        r = rollout(model, sd, 0, steps, every=0, keep_frames=False, boundary_layers=layers)
        rec = r.to_metrics((100, 1000), physics_cost=physics_cost(sd.scene, 1000))
        rec["size"] = [sd.scene.rows, sd.scene.cols]
        recs.append(rec)
    out = {"scenes": recs}
    if long > steps and all(r["stop_reason"] is None for r in recs):
        lrec = []
        for i in test_ds.scene_indices:
            sd = test_ds.read_scene(i)
            r = rollout(model, sd, 0, long, every=0, keep_frames=False,
                        boundary_layers=layers)
            lrec.append({"scene": i, "stable_steps": r.stable_steps,
                         "stop_reason": r.stop_reason,
                         "rel_rmse_final": r.to_metrics()["rel_rmse_final"]})
        out["long"] = lrec
    return out


def row_text(name: str, res: dict, steps: int) -> str:
    st = [r["stable_steps"] for r in res["scenes"]]
    r100 = [r["rel_rmse_at"].get("100") for r in res["scenes"]]
    r1k = [r["rel_rmse_at"].get(str(min(1000, steps))) for r in res["scenes"]]
    sp = [r.get("speedup") for r in res["scenes"] if r.get("speedup")]

    def med(v):
        v = [t for t in v if t is not None]
        return f"{np.median(v):.3g}" if v else "-"

    def cnt(v):
        return f"{sum(t is not None for t in v)}/{len(v)}"

    long = res.get("long")
    lt = "-" if not long else (f"{int(np.median([r['stable_steps'] for r in long]))} / "
                               f"{min(r['stable_steps'] for r in long)} (final rel_rmse "
                               f"{med([r['rel_rmse_final'] for r in long])})")
    return (f"| {name} | {int(np.median(st))} / {min(st)} | {med(r100)} ({cnt(r100)}) | "
            f"{med(r1k)} ({cnt(r1k)}) | {lt} | {med(sp)} |")


def table_text(results: dict, steps: int, long: int) -> str:
    header = ("| row | stable steps median / min | rel_rmse @100 median (n) | rel_rmse @1000 "
              f"median (n) | stable steps of {long} (median / min) | speedup median |\n"
              "|---|---|---|---|---|---|")
    return "\n".join([header] + [row_text(n, r, steps) for n, r in results.items()])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--train", type=int, default=8, help="training scenes (8)")
    p.add_argument("--test", type=int, default=4, help="held-out scenes (4)")
    p.add_argument("--steps", type=int, default=1000, help="rollout horizon (1000)")
    p.add_argument("--long", type=int, default=100000,
                   help="horizon for rows stable on every held-out scene (100000)")
    p.add_argument("--epochs", type=int, default=10, help="MLP epochs (10)")
    p.add_argument("--knn-rows", type=int, default=30000, help="k-NN training rows cap")
    p.add_argument("--dagger-rounds", type=int, default=2)
    p.add_argument("--only", nargs="*", help="run only these rows (by name)")
    p.add_argument("--render", action="store_true",
                   help="only print the table of an existing OUT/study.json")
    args = p.parse_args(argv)
    if args.render:
        doc = json.loads((args.out / "study.json").read_text())
        steps = int(doc["args"]["steps"])
        print(table_text(doc["results"], steps, int(doc["args"]["long"])))
        print("\n" + doc["note"])
        return 0
    from learn.spring import SpringBasis, train_spring
    from rollout.dagger import run_dagger
    from rollout.models import PhysicsModel, load_rollout_model

    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    ds = datasets(out, args.train, args.test)
    mlp = {"hidden": 128, "depth": 3, "epochs": args.epochs, "batch_size": 1024}
    rows: dict[str, tuple] = {}

    def fv(target="a_pre", fs="study-k3b3"):
        return features(out, ds["train"], fs, target)

    def add(name, build, layers=0):
        if args.only and name not in args.only:
            return
        rows[name] = (build, layers)

    add("MLP, virtual edges, a_pre", lambda: train(out, "mlp", fv(), "mlp", mlp))
    add("MLP, sentinel edges, a_pre",
        lambda: train(out, "mlp-sentinel", fv(fs="study-sentinel"), "mlp", mlp))
    add("MLP, virtual edges, a_post",
        lambda: train(out, "mlp-post", fv("a_post"), "mlp", mlp))
    add("k-NN k=1", lambda: train(out, "knn1", fv(), "knn",
                                  {"n_neighbors": 1, "algorithm": "kd_tree"},
                                  max_rows=args.knn_rows))
    add("k-NN k=5", lambda: train(out, "knn5", fv(), "knn",
                                  {"n_neighbors": 5, "algorithm": "kd_tree"},
                                  max_rows=args.knn_rows))
    add("forest (32 extra trees)", lambda: train(out, "forest", fv(), "forest",
                                                 {"n_estimators": 32, "variant": "extra",
                                                  "min_samples_leaf": 5}))
    add("MLP + 2 boundary layers", lambda: train(out, "mlp", fv(), "mlp", mlp), layers=2)
    add("MLP + noise (0.02 h, physics labels)",
        lambda: train(out, "mlp-noise", fv(), "mlp", mlp, noise=0.02,
                      dataset=ds["train"].path))

    def dagger():
        src = train(out, "mlp", fv(), "mlp", mlp)
        dst = out / "model-mlp-dagger"
        if not (dst / "model.json").is_file() or "dagger" not in json.loads(
                (dst / "model.json").read_text()):
            shutil.rmtree(dst, ignore_errors=True)
            shutil.copytree(src, dst)
            run_dagger(dst, fv(), ds["train"], args.dagger_rounds, None, steps=500,
                       drift=1e-3, collect_every=10, max_states=20, log=lambda *a: None)
        return dst

    add(f"MLP + DAgger ({args.dagger_rounds} rounds)", dagger)
    add("MLP, stencil-k5b1 (+material, own v)",
        lambda: train(out, "mlp-k5", fv(fs="stencil-k5b1"), "mlp", mlp))

    def spring(material):
        def build():
            d = out / f"model-spring{'' if material else '-blind'}"
            if not (d / "model.json").is_file():
                train_spring(ds["train"], d, None, basis=SpringBasis(material=material))
            return d
        return build

    add("spring law per offset (conservative, material-scaled)", spring(True))
    add("spring law per offset (conservative, material-blind)", spring(False))
    add("physics (reference)", lambda: "physics")

    results = {}
    for name, (build, layers) in rows.items():
        t1 = time.time()
        spec = build()
        model = PhysicsModel() if spec == "physics" else load_rollout_model(spec)
        res = evaluate(model, ds["test"], args.steps, args.long, layers)
        res["model"] = str(spec)
        res["seconds"] = time.time() - t1
        results[name] = res
        print(row_text(name, res, args.steps), flush=True)
    sizes = ", ".join(f"{ds['test'].read_scene(i).scene.rows}x"
                      f"{ds['test'].read_scene(i).scene.cols}"
                      for i in ds["test"].scene_indices)
    table = table_text(results, args.steps, args.long)
    note = (f"{args.train} training scenes (8-14 a side), {args.test} held-out scenes ({sizes}),"
            f" horizon {args.steps}; (n) = scenes still stable at that step; "
            f"total {time.time() - t0:.0f} s")
    print("\n" + table + "\n\n" + note)
    (out / "study.json").write_text(json.dumps({"args": {k: str(v) for k, v in
                                                         vars(args).items()},
                                                "table": table, "note": note,
                                                "results": results}, indent=1))
    (out / "study.md").write_text(table + "\n\n" + note + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
