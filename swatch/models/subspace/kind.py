"""The subspace model as a model kind: a reduced-order model of one scene family (a PCA basis
of its states and an MLP advancing the reduced state K solver steps), trained on a family
dataset's trajectories, with its strain band and tethers as rollout-only parameters."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from swatch.core.params import option
from swatch.models.base import ModelKind, RunOptions
from swatch.models.options import DaggerOptions


@dataclass(frozen=True)
class SubspaceParams(DaggerOptions):
    components: int | None = option(None, "PCA components of the basis (default: by "
                                    "--energy)", metavar="C")
    energy: float | None = option(None, "fewest components holding this fraction of the "
                                  "states' variance (0.9999 when --components is not given)")
    k_steps: int = option(50, "solver steps per network evaluation; a multiple of the "
                          "dataset's save_every", metavar="K")
    state: str = option("velocity", "the reduced state's second half: velocities projected "
                        "on the basis, or the positions' change over the last K steps",
                        choices=("velocity", "history"))
    hidden: int = option(256, "width of the network's hidden layers")
    depth: int = option(3, "hidden layers")
    activation: str = option("silu", "nonlinearity", choices=("relu", "tanh", "silu", "gelu"))
    lr: float = option(1e-3, "AdamW learning rate")
    unroll_lr: float | None = option(None, "learning rate of the unroll epochs (default "
                                     "--lr / 4)")
    weight_decay: float = option(0.0, "AdamW weight decay")
    batch_size: int = option(256, "windows per global batch")
    epochs: int = option(20, "epochs of one-step windows")
    unroll: int = option(8, "longest window of unrolled model steps; windows double from 2 "
                         "up to it over the unroll epochs", metavar="W")
    unroll_epochs: int = option(20, "epochs of unrolled windows")
    state_noise: float = option(0.01, "noise on each window's start state, x each reduced "
                                "coordinate's std", metavar="SIGMA")
    clip: float = option(1.0, "clip the gradient's global norm (0: off)")
    sample_stride: int = option(1, "window starts every N saved frames, shifted by one every "
                                "epoch")
    basis_stride: int = option(1, "fit the basis on every N-th saved frame")
    basis_method: str = option("auto", "full covariance eigendecomposition or block subspace "
                               "iteration (auto: exact up to D = 4096)",
                               choices=("auto", "exact", "subspace"))
    velocity_weight: float = option(1.0, "weight of the velocity error")
    component_weight: float = option(0.1, "share of the per-component standardised error in "
                                     "the loss")
    strain_weight: float = option(0.0, "the stability loss: weight of the decoded cloth's "
                                  "spring strain beyond --strain-margin on every unrolled "
                                  "step (0: off)", metavar="W")
    strain_margin: float = option(0.1, "strain the stability loss leaves free: springs "
                                  "within 1 +- M of rest cost nothing", metavar="M")
    backend: str = option("mpi", "gradient all-reduce", choices=("mpi", "gloo"))
    project_strain: float | None = option(None, "the strain band: keep the decoded cloth's "
                                          "structural and shear springs within 1 +- EPS of "
                                          "rest (rollout-only; `swatch derive` changes it)",
                                          metavar="EPS")
    project_every: int = option(1, "apply the band every M network evaluations", metavar="M")
    project_sweeps: int = option(10, "at most S Gauss-Seidel sweeps per projection",
                                 metavar="S")
    project_tether: float | None = option(None, "tethers in the band: every free vertex "
                                          "within 1 + T of its rest distance from each pin",
                                          metavar="T")
    train_scenes: tuple[int, ...] | None = option(None, "train on these scenes (default: the "
                                                  "dataset config's train split)", metavar="I")
    val_scenes: tuple[int, ...] | None = option(None, "with --train-scenes: the val scenes",
                                                metavar="I")
    split_seed: int = option(0, "seed of the split hash (as `swatch features --split-seed`)")
    basis_cache: str | None = option(None, "keep the data's basis (256 leading components) in "
                                     "DIR and reuse it for other models of the same data and "
                                     "split", metavar="DIR")
    # DAgger (see dagger.py): rollouts far past the data, every state kept, windows of physics
    dagger_steps: int = option(20000, "steps of the model's own rollouts from the start of "
                               "training scenes")
    dagger_drift: float = option(0.0, "collect visited states whose rel_rmse exceeds this")
    dagger_every: int = option(1000, "candidate states every N rollout steps")
    dagger_scene_stride: int = option(4, "roll out on every N-th train scene")
    dagger_window: int = option(4, "model steps of physics from each kept state, the window "
                                "trained on", metavar="W")
    dagger_epochs: int = option(10, "epochs per round")
    dagger_max_stretch: float = option(2.0, "skip visited states stretched past this")


#: option -> SubspaceModel parameter where the names differ
_RENAMED = {"components": "n_components", "state_noise": "noise"}
_NOT_ESTIMATOR = ("train_scenes", "val_scenes", "split_seed", "basis_cache")


class SubspaceKind(ModelKind):
    name = "subspace"
    summary = "reduced-order model of one scene family: PCA basis + MLP stepping K steps"
    Params = SubspaceParams
    source = "dataset"
    codec, weights_file = "torch", "weights.pt"
    rollout_params = ("project_strain", "project_every", "project_sweeps", "project_tether")
    dagger = True

    def estimator_params(self, params, seed: int) -> dict:
        from dataclasses import fields

        out = {_RENAMED.get(f.name, f.name): getattr(params, f.name) for f in fields(params)
               if f.name not in _NOT_ESTIMATOR and not f.name.startswith("dagger")}
        return {**out, "seed": seed}

    def check(self, params) -> None:
        if params.components is not None and params.energy is not None:
            raise ValueError("give --components or --energy, not both")
        if params.val_scenes and not params.train_scenes:
            raise ValueError("--val-scenes needs --train-scenes")
        if params.dagger and params.state != "velocity":
            raise ValueError("subspace: DAgger rounds need --state velocity")
        for name in ("dagger_window", "dagger_epochs"):
            if getattr(params, name) < 1:
                raise ValueError(f"{name} must be >= 1")

    def train(self, params, source: Path, out: Path, comm, run: RunOptions) -> None:
        from swatch.core import params as opts
        from swatch.models.subspace.train import train_subspace

        self.check(params)
        train_subspace(source, out, self.estimator_params(params, run.seed), comm,
                       train_scenes=list(params.train_scenes) if params.train_scenes else None,
                       val_scenes=list(params.val_scenes or ()) if params.train_scenes
                       else None, split_seed=params.split_seed, threads=run.threads,
                       basis_cache=params.basis_cache,
                       extra={"options": opts.to_dict(params)}, kind=self)

    def from_state(self, meta: dict, state):
        from swatch.models.subspace.model import SubspaceModel

        return SubspaceModel.from_state(dict(meta["params"]), state, int(meta["n_features"]),
                                        int(meta["n_outputs"]), meta=meta)

    def rollout_model(self, loaded, name: str | None = None):
        from swatch.models.subspace.rollout import SubspaceRollout

        return SubspaceRollout(loaded, name)

    def set_rollout_params(self, est, changes: dict) -> None:
        est.set_params(**changes)
        est.check_projection()

    def capacity(self, meta: dict) -> dict:
        p = meta.get("params") or {}
        c = dict(meta.get("capacity") or {})
        if "parameters" in c and "n_weights" not in c:
            c["n_weights"] = int(c["parameters"])
        if p.get("project_strain") is not None:  # the strain band: eps / every / sweeps
            c["band"] = (f"{float(p['project_strain']):g}/{int(p.get('project_every', 1))}"
                         f"/{int(p.get('project_sweeps', 10))}")
            if p.get("project_tether") is not None:  # ... and its tethers' slack
                c["band"] += f"/t{float(p['project_tether']):g}"
        return c

    def family(self, meta: dict) -> str:
        banded = (meta.get("params") or {}).get("project_strain") is not None
        return "subspace-band" if banded else "subspace"  # the band: another line

    def dagger_label(self, model, scene_data, result, frames, round_, params):
        from swatch.models.subspace.dagger import label

        return label(model, scene_data, result, frames, params)

    def dagger_retrain(self, out, source, params, collected, round_, comm, run):
        from swatch.models.subspace.dagger import retrain

        retrain(self, Path(out), Path(source), params, collected, round_, comm, run)
