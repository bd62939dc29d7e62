"""`swatch train`: `learn.train`, the learned spring law, and DAgger rounds (`--dagger N`).

DAgger needs rollouts (the `rollout` package), and `learn` must not import `rollout`, so the
command that combines them lives here, above both: it trains with `learn.train.run`, then
hands the fresh model to `rollout.dagger.run_dagger`, which rolls it out on training scenes,
relabels the drifted states with the physics, retrains, and records each round in model.json.
`--model spring` fits the conservative spring law (`learn.spring`) on the train-split scenes
of FEATS, read from the source dataset (it needs states along springs, not box features).
"""

from __future__ import annotations

import argparse
import sys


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


def train_spring(args: argparse.Namespace, comm) -> None:
    """Fit the spring law on the train split of FEATS (states from --dataset) and save it."""
    from factory.shards import Dataset
    from learn.featfiles import FeatureData
    from learn.spring import SpringBasis
    from learn.spring import train_spring as fit

    ds = Dataset(args.dataset)
    feats = FeatureData(args.feats)
    scenes = feats.require_scenes(ds)
    law = fit(ds, args.out, comm, scenes,
              SpringBasis(material=not args.spring_blind),
              frame_stride=args.spring_frame_stride,
              meta={"splits": feats.meta.get("splits"), "source": feats.meta.get("source")})
    if comm.Get_rank() == 0:
        print(f"swatch train: spring law on {len(scenes)} train scenes, "
              f"{len(law.coef_)} coefficients -> {args.out}")


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.model == "spring" and args.dagger:
        ap.error("--dagger is for per-vertex models, not the spring law")
    if (args.model == "spring" or args.dagger) and not args.dataset:
        ap.error(f"{'--model spring' if args.model == 'spring' else '--dagger'} needs "
                 "--dataset DIR (the source dataset of FEATS)")
    from learn.train import run
    from swatch.mpi import abort_on_error, rank_env_threads, world

    rank_env_threads()
    comm = world()
    with abort_on_error(comm):
        if args.model == "spring":
            train_spring(args, comm)
            return 0
        run(args, comm)
        if args.dagger:
            from rollout.dagger import run_dagger

            run_dagger(args.out, args.feats, args.dataset, args.dagger, comm,
                       scenes=args.dagger_scenes, steps=args.dagger_steps,
                       drift=args.dagger_drift, collect_every=args.dagger_every,
                       max_states=args.dagger_max_states, seed=args.seed,
                       max_rows=args.max_rows, threads=args.threads)
    return 0


if __name__ == "__main__":
    sys.exit(main())
