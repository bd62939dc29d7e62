"""`swatch train subspace DATASET --out MODEL`: fit a subspace model into a model
directory (the same format as every other model: `model.json` + `weights.pt`).

The positional argument is the dataset itself (`subspace.trajectories` says why: the model needs
whole trajectories in frame order). Every accepted scene must be one family
(`subspace.family.check_family`); scenes split by the dataset config's fractions
(`learn.features.split_of`, so `swatch rollout --split` finds them in `model.json`), or by
explicit lists. Besides the fit, it measures the basis' truncation error on the val scenes
(states the basis never saw) against the number of components, and records it.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from swatch.core.atomic import sha256_file
from swatch.factory.shards import Dataset, DatasetError
from swatch.models.source import source_record
from swatch.models.subspace.model import SubspaceModel
from swatch.models.subspace.trajectories import basis_rows, load_family
from swatch.models.weights import LoadedModel, read_model, write_model


def open_dataset(path: str | Path) -> Dataset:
    """The dataset at `path`; a feature or model directory is refused by name."""
    p = Path(path)
    if (p / "features.json").is_file():
        raise DatasetError(f"{p} is a feature directory: the subspace kind reads the dataset "
                           "itself (whole trajectories), pass the dataset directory")
    return Dataset(p)


def component_counts(n: int) -> list[int]:
    """1, 2, 4, ... up to n, and n."""
    out, c = [], 1
    while c < n:
        out.append(c)
        c *= 2
    return out + [n]


def truncation_report(model: SubspaceModel, dataset: Dataset, scenes: list[int], comm=None
                      ) -> dict:
    """rel_rmse of projecting held-out states on the first n components, n = 1, 2, 4, ...:
    per count the median and max over scenes at the frame nearest step 1,000, and the mean
    over every frame. Scenes are this rank's share; rank 0 gathers."""
    counts = component_counts(model.n_components_)
    rows = []
    for i in scenes:
        X = basis_rows(dataset, [i], 1)
        r = model.basis_.truncation_rmse(X, counts) / model.width_
        f1k = min(X.shape[0] - 1, round(1000 / model.save_every_))
        rows.append((int(i), r[:, f1k], r.mean(axis=1)))
    if comm is not None and comm.Get_size() > 1:
        rows = [r for part in comm.allgather(rows) for r in part]
    if not rows:
        return {}
    at = np.array([r[1] for r in rows])
    mean = np.array([r[2] for r in rows])
    return {"scenes": len(rows), "unit": "rel_rmse (RMS vertex distance / rest width)",
            "components": {str(n): {"median_at_1000": float(np.median(at[:, j])),
                                    "max_at_1000": float(at[:, j].max()),
                                    "mean_all_frames": float(mean[:, j].mean()),
                                    "energy": model.basis_.energy_of(n)}
                           for j, n in enumerate(counts)}}


def train_subspace(dataset_path: str | Path, out: str | Path, params: dict, comm=None, *,
                   train_scenes: list[int] | None = None, val_scenes: list[int] | None = None,
                   split_seed: int = 0, threads: int = 1, log=None,
                   basis_cache: str | Path | None = None, extra: dict | None = None,
                   kind=None) -> LoadedModel:
    """Fit a `SubspaceModel` on a family dataset and write the model directory (rank 0;
    `kind`: the subspace kind); returns the model read back from disk on every rank."""
    if kind is None:
        raise ValueError("train_subspace: pass kind= (the subspace kind) to write a model")
    rank = 0 if comm is None else comm.Get_rank()
    size = 1 if comm is None else comm.Get_size()
    say = (log or print) if rank == 0 else (lambda *a, **k: None)
    out = Path(out)
    if (out / "dataset.json").exists() or (out / "features.json").exists():
        raise ValueError(f"{out} holds a dataset or features: use another --out")
    ds = open_dataset(dataset_path)
    t0 = time.perf_counter()
    data = load_family(ds, comm, train=train_scenes, val=val_scenes, split_seed=split_seed)
    est = SubspaceModel(**params)
    est._check(data.save_every)  # a bad K is refused before anything is read
    say(f"swatch train: subspace on {len(data.splits['train'])} train / "
        f"{len(data.splits['val'])} val trajectories of {ds.path} ({size} rank(s)); "
        f"inputs: {', '.join(data.constants) or 'no scene constants'} + wind / handle")
    t_load = time.perf_counter() - t0
    t1 = time.perf_counter()
    est.fit(data, comm, checkpoint_dir=out / "checkpoint", threads=threads, log=say,
            basis_cache=basis_cache)
    t_fit = time.perf_counter() - t1
    trunc = truncation_report(est, ds, data.val, comm)
    checksum = sha256_file(ds.path / "dataset.json") if rank == 0 else None
    last = est.history_[-1] if est.history_ else {}
    best = next((h for h in est.history_ if h["epoch"] == est.best_epoch_), last)
    meta = {
        "target": "reduced_state", "training_checksum": checksum,
        "dataset_path": str(ds.path.resolve()), "source": source_record(ds),
        "splits": data.splits, "split_seed": int(split_seed),
        "metrics": {"val": {k: v for k, v in best.items() if k.startswith("val_")},
                    "truncation_val": trunc},
        "training": {"seconds": t_fit, "load_seconds": t_load, "ranks": size,
                     "threads_per_rank": threads, "history": est.history_,
                     "best_epoch": est.best_epoch_,
                     "stability": {"noise": float(est.noise),
                                   "noise_unit": "x each reduced coordinate's std, added to "
                                                 "the window's start state",
                                   "unroll": int(est.unroll),
                                   "unroll_epochs": int(est.unroll_epochs),
                                   "one_step_epochs": int(est.epochs),
                                   "loss": "every unrolled step, gradient through the unroll",
                                   "strain_loss": est.strain_truth_},
                     "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")},
    }
    meta.update(extra or {})
    loaded = None
    if rank == 0:
        doc = write_model(out, est, meta, kind)
        loaded = read_model(out, kind)  # prove the files round-trip
        z = est.encode(est.basis_.mean_, np.zeros(est.basis_.n_features_in_))
        e = np.zeros(len(est.time_inputs_), np.float32)
        c = np.zeros(len(est.constants_), np.float32)
        if not np.array_equal(loaded.estimator.step(z, e, e, c), est.step(z, e, e, c)):
            raise RuntimeError(f"{out}: the reloaded model steps differently from the trained "
                               "one")
        shutil.rmtree(out / "checkpoint", ignore_errors=True)
        cap = doc["capacity"]
        say(f"  {cap['components']} components, K = {cap['k_steps']}, {cap['depth']}x"
            f"{cap['hidden']} ({cap['parameters']} parameters); best epoch "
            f"{est.best_epoch_ + 1}" + (f", val rel_rmse@1000 (reduced) "
                                         f"{best['val_rel_rmse_1000']:.4g}"
                                         if "val_rel_rmse_1000" in best else ""))
        say(f"  wrote {out}/model.json + weights.pt")
    if comm is not None and size > 1:
        comm.Barrier()
        loaded = read_model(out, kind) if rank != 0 else loaded
    return loaded
