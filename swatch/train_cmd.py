"""`swatch train`: `learn.train` plus optional DAgger self-correction rounds (`--dagger N`).

DAgger needs rollouts (the `rollout` package), and `learn` must not import `rollout`, so the
command that combines them lives here, above both: it trains with `learn.train.main`, then
hands the fresh model to `rollout.dagger.run_dagger`, which rolls it out on training scenes,
relabels the drifted states with the physics, retrains, and records each round in model.json.
"""

from __future__ import annotations

import argparse
import sys

DAGGER_FLAGS = {"--dagger": 1, "--dagger-steps": 1, "--dagger-drift": 1,
                "--dagger-max-states": 1, "--dagger-every": 1, "--dagger-scenes": None}


def build_parser() -> argparse.ArgumentParser:
    from learn.train import _parser

    ap = _parser()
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
    """argv without the DAgger options (what `learn.train.main` accepts)."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        key = a.split("=", 1)[0]
        if key in DAGGER_FLAGS:
            if "=" in a:
                i += 1
            elif DAGGER_FLAGS[key] is None:
                i += 1
                while i < len(argv) and not argv[i].startswith("--"):
                    i += 1
            else:
                i += 1 + DAGGER_FLAGS[key]
            continue
        out.append(a)
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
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
