"""The coarse model as a model kind: the `physics-coarse:S` sheet plus learned pair forces and a
learned lift, fitted by exact least squares on a dataset's train split (docs/coarse.md)."""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from swatch.core.params import option
from swatch.models.base import ModelKind, RunOptions


@dataclass(frozen=True)
class CoarseParams:
    coarsen: int = option(2, "coarse grid stride S: about every S-th row and column "
                          "(the physics-coarse:S sheet)", metavar="S")
    bend: str = option("scaled", "the coarse sheet's bending rule (as physics-coarse:S:bend=)",
                       choices=("scaled", "kept"))
    hidden: int = option(16, "hinge units of each family's pair correction (knots at "
                         "quantiles of the coarse stretches)")
    forces: bool = option(True, "learned pair forces on the coarse grid (--no-forces: the "
                          "coarse physics alone)")
    lift: str = option("learned", "coarse-to-fine map: bilinear plus a learned local linear "
                       "map, or bilinear alone", choices=("learned", "bilinear"))
    alpha: float = option(1e-6, "ridge of the pair correction, relative to the mean "
                          "diagonal of its normal equations")
    lift_alpha: float = option(1e-6, "ridge of the lift, relative likewise")
    restrict: str = option("average", "the coarse target acceleration: the mean over the "
                           "coarse vertex's patch (the adjoint of the bilinear map), or the "
                           "down map's value at the vertex", choices=("average", "inject"))
    target: str = option("accel", "what the pair forces are fitted to: the residual "
                         "acceleration at the restricted states, or the position the coarse "
                         "sheet misses over a stored-frame interval (first order)",
                         choices=("accel", "trajectory"))
    frame_stride: int = option(1, "use every N-th stored frame of each train scene")
    split_seed: int = option(0, "seed of the split hash (as `swatch features --split-seed`)")


#: the estimator's hyper-parameters among the options
_ESTIMATOR = ("coarsen", "bend", "hidden", "forces", "lift", "alpha", "lift_alpha",
              "restrict", "target")


class CoarseKind(ModelKind):
    name = "coarse"
    summary = "the coarse-grid sheet plus learned pair forces and a learned lift (any cloth)"
    Params = CoarseParams
    source = "dataset"
    codec, weights_file = "npz", "weights.npz"

    def estimator(self, params):
        from swatch.models.coarse.model import CoarseNet

        est = CoarseNet(**{k: getattr(params, k) for k in _ESTIMATOR})
        est._check()
        return est

    def check(self, params) -> None:
        self.estimator(params)
        if params.frame_stride < 1:
            raise ValueError(f"frame_stride must be >= 1, got {params.frame_stride}")

    def train(self, params, source: Path, out: Path, comm, run: RunOptions) -> None:
        from swatch.core import params as opts
        from swatch.factory.shards import Dataset
        from swatch.learn.splits import dataset_splits
        from swatch.models.coarse.train import fit_coarse
        from swatch.models.source import source_record
        from swatch.models.weights import write_model

        self.check(params)
        est = self.estimator(params)
        ds = Dataset(source)
        splits = dataset_splits(ds, params.split_seed)
        if not splits["train"]:
            raise ValueError(f"{ds.path}: no scene falls in the train split of its config")
        rank, size = comm.Get_rank(), comm.Get_size()
        t0 = time.perf_counter()
        mine = (ds.read_scene(i) for i in splits["train"][rank::size])
        info = fit_coarse(est, mine, comm, params.frame_stride,
                          checkpoint_dir=out / "checkpoint")
        info.update(seconds=time.perf_counter() - t0, ranks=size)
        if rank == 0:
            write_model(out, est, {"options": opts.to_dict(params), "splits": splits,
                                   "splits_from": "dataset config",
                                   "split_seed": params.split_seed,
                                   "source": source_record(ds), "training": info,
                                   "n_weights": est.n_weights()}, self)
            shutil.rmtree(out / "checkpoint", ignore_errors=True)
            print(f"swatch train: coarse S={est.coarsen} on {len(info['scenes'])} train "
                  f"scenes, {est.n_weights()} weights -> {out}")
        comm.Barrier()

    def from_state(self, meta: dict, state):
        from swatch.models.coarse.model import CoarseNet

        return CoarseNet.from_state(dict(meta["params"]), state)

    def rollout_model(self, loaded, name: str | None = None):
        est = loaded.estimator
        if name:
            est.name = name
        return est

    def capacity(self, meta: dict) -> dict:
        p = meta.get("params") or {}
        cap = {"S": int(p.get("coarsen", 0)), "hidden": int(p.get("hidden", 0)),
               "forces": bool(p.get("forces", True)), "lift": p.get("lift")}
        if meta.get("n_weights") is not None:
            cap["n_weights"] = int(meta["n_weights"])
        return cap
