"""`swatch train`: `learn.train`, the learned spring law, and DAgger rounds (`--dagger N`).

DAgger needs rollouts (the `rollout` package), and `learn` must not import `rollout`, so the
command that combines them lives here, above both: it trains with `learn.train.main`, then
hands the fresh model to `rollout.dagger.run_dagger`, which rolls it out on training scenes,
relabels the drifted states with the physics, retrains, and records each round in model.json.
`--model spring` fits the conservative spring law (`learn.spring`) on the train-split scenes
of FEATS, read from the source dataset (it needs states along springs, not box features).
"""

from __future__ import annotations

import argparse
import sys

SPRING_FLAGS = {"--spring-blind": 0, "--spring-frame-stride": 1}
DAGGER_FLAGS = {"--dagger": 1, "--dagger-steps": 1, "--dagger-drift": 1,
                "--dagger-max-states": 1, "--dagger-every": 1, "--dagger-scenes": None}


def build_parser() -> argparse.ArgumentParser:
    from learn.train import build_parser as train_parser

    ap = train_parser(extra_kinds=("spring",))
    s = ap.add_argument_group("spring (the conservative learned spring law; needs --dataset)")
    s.add_argument("--spring-blind", action="store_true",
                   help="one force curve per spring offset for every cloth (do not scale the "
                        "basis by each scene's stiffness/mass)")
    s.add_argument("--spring-frame-stride", type=int, default=1,
                   help="use every K-th saved frame of each train scene (1)")
    g = ap.add_argument_group("self-correction (DAgger; needs --dataset)")
    g.add_argument("--dagger", type=int, default=0, metavar="ROUNDS",
                   help="after training, run ROUNDS rounds of DAgger: roll the model out on "
                        "training scenes, relabel drifted states with the physics, retrain")
    g.add_argument("--dagger-steps", type=int, default=500,
                   help="rollout steps per scene and round (500)")
    g.add_argument("--dagger-drift", type=float, default=1e-3,
                   help="collect visited states whose rel_rmse exceeds this (1e-3)")
    g.add_argument("--dagger-max-states", type=int, default=20,
                   help="at most this many collected states per scene and round (20)")
    g.add_argument("--dagger-every", type=int, default=10,
                   help="candidate states every E rollout steps (10)")
    g.add_argument("--dagger-scenes", type=int, nargs="+",
                   help="training scenes to roll out on (default: the train split)")
    return ap


def split_argv(argv: list[str]) -> list[str]:
    """argv without the DAgger and spring options (what `learn.train.main` accepts)."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        key = a.split("=", 1)[0]
        flags = {**DAGGER_FLAGS, **SPRING_FLAGS}
        if key in flags:
            if "=" in a:
                i += 1
            elif flags[key] is None:
                i += 1
                while i < len(argv) and not argv[i].startswith("--"):
                    i += 1
            else:
                i += 1 + flags[key]
            continue
        out.append(a)
        i += 1
    return out


def train_spring_cmd(args: argparse.Namespace) -> int:
    """Fit the spring law on the train split of FEATS (states from --dataset) and save it."""
    if not args.dataset:
        print("swatch train: --model spring needs --dataset DIR (the source dataset of FEATS)",
              file=sys.stderr)
        return 2
    from factory.shards import Dataset
    from learn.featfiles import FeatureData
    from learn.spring import SpringBasis, train_spring
    from swatch.mpi import abort_on_error, world

    comm = world()
    with abort_on_error(comm):
        feats = FeatureData(args.feats)
        scenes = sorted(int(s) for s in feats.meta.get("splits", {}).get("train", []))
        if not scenes:
            raise ValueError(f"{args.feats}: no train-split scenes recorded")
        ds = Dataset(args.dataset)
        missing = sorted(set(scenes) - set(ds.scene_indices))
        if missing:
            raise ValueError(f"dataset {args.dataset} lacks train scenes {missing[:8]} of "
                             f"{args.feats}: pass the dataset the features were built from")
        law = train_spring(ds, args.out, comm, scenes,
                           SpringBasis(material=not args.spring_blind),
                           frame_stride=args.spring_frame_stride)
        if comm.Get_rank() == 0:
            print(f"swatch train: spring law on {len(scenes)} train scenes, "
                  f"{len(law.coef_)} coefficients -> {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.model == "spring":
        if args.dagger:
            print("swatch train: --dagger is for per-vertex models, not the spring law",
                  file=sys.stderr)
            return 2
        return train_spring_cmd(args)
    from learn.train import main as train_main

    rc = train_main(split_argv(argv))
    if rc or not args.dagger:
        return rc
    if not args.dataset:
        print("swatch train: --dagger needs --dataset DIR (the scenes to roll out on)",
              file=sys.stderr)
        return 2
    from rollout.dagger import run_dagger
    from swatch.mpi import abort_on_error, world

    comm = world()
    with abort_on_error(comm):
        run_dagger(args.out, args.feats, args.dataset, args.dagger, comm,
                   scenes=args.dagger_scenes, steps=args.dagger_steps,
                   drift=args.dagger_drift, collect_every=args.dagger_every,
                   max_states=args.dagger_max_states, seed=args.seed,
                   max_rows=args.max_rows, threads=args.threads)
    return 0


if __name__ == "__main__":
    sys.exit(main())
