"""`swatch verify DIR`: check every shard of a dataset against its dataset.json.

Each shard must be a regular file (a symbolic link is named as one, never followed), exist,
have the recorded size (else it is named "truncated") and sha256 (else "altered"), and open
cleanly in a child process (`swatch.h5safe`: a crash or a hang of the HDF5 library there, an
external link, a virtual dataset or external storage make it "unsafe"); `--deep` also opens
every shard here and checks its scene groups, shapes and dtypes. `--crossings` also counts,
per scene, the saved frames where the cloth passes through itself (`swatch.factory.crossings`:
one layer through another, and creases folded over their neighbouring quad), a property of the
physics rather than of the files, so it never changes the exit status. Exit status: 0 when all
shards are intact, 1 when any is missing/truncated/altered/unsafe or a link, 2 when the directory is
not a readable dataset. Under `mpiexec -n N` ranks check disjoint shards; rank 0 shows a
progress bar (`--no-progress` silences it).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from swatch.core.mpi import abort_on_error, collective_error, collective_exit, dynamic_items, world
from swatch.core.progress import SharedProgress
from swatch.factory.crossings import frame_crossings
from swatch.factory.shards import Dataset, DatasetError, verify_shard


def scene_crossings(sd) -> dict:
    """Frames of one stored scene where layers cross and where only creases do."""
    n = frame_crossings(sd.x, sd.scene.rows, sd.scene.cols)
    any_, layers = n[:, 0] > 0, n[:, 1] > 0
    first = int(np.argmax(layers)) if layers.any() else None
    return {"index": sd.index, "frames": len(n), "self_collision": sd.scene.self_collision,
            "layer_frames": int(layers.sum()), "crease_frames": int((any_ & ~layers).sum()),
            "first_layer_step": None if first is None else first * sd.scene.save_every}


def print_crossings(path, rows: list[dict]) -> None:
    bad = [r for r in rows if r["layer_frames"]]
    for r in bad:
        print(f"{path}: scene {r['index']}: layers cross in {r['layer_frames']} of "
              f"{r['frames']} frames (first at step {r['first_layer_step']})")
    creased = sum(r["crease_frames"] > 0 for r in rows)
    print(f"{path}: crossings: {len(bad)} of {len(rows)} scenes pass through themselves, in "
          f"{sum(r['layer_frames'] for r in bad)} of {sum(r['frames'] for r in rows)} frames; "
          f"{creased} scenes fold a crease over its neighbour only (in "
          f"{sum(r['crease_frames'] for r in rows)} frames)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swatch verify",
        description="Check every shard of a dataset directory against dataset.json (size and "
                    "sha256) and name any shard that is missing, truncated, altered or a "
                    "symbolic link. "
                    "Exit 0 if intact, 1 if any shard is bad, 2 if DIR is not a dataset.")
    p.add_argument("dataset", metavar="DIR", help="dataset directory (holds dataset.json)")
    p.add_argument("--deep", action="store_true",
                   help="also open every shard and check its scenes, shapes and dtypes")
    p.add_argument("--crossings", action="store_true",
                   help="also count the frames where each scene's cloth passes through itself")
    p.add_argument("-q", "--quiet", action="store_true", help="print problems only")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    comm = world()
    rank = comm.Get_rank()
    with abort_on_error(comm):
        try:
            ds = Dataset(args.dataset)
        except (DatasetError, ValueError, KeyError) as e:  # every rank sees the same error
            return collective_error(comm, "verify", e)
        mine, cross = [], []
        bar = SharedProgress(comm, len(ds.shards), not (args.no_progress or args.quiet),
                             "verify", unit="shard")
        for k in dynamic_items(comm, len(ds.shards)):
            p = verify_shard(ds.path, ds.shards[k], ds.config, deep=args.deep)
            if p:
                mine.append((k, p))
            elif args.crossings:
                cross += [scene_crossings(sd) for sd in ds.iter_shard(ds.shards[k].name)]
            bar.add(1)
        bar.finish()
        gathered = comm.gather(mine, root=0)
        crossed = comm.gather(cross, root=0)
        bad = 0
        if rank == 0:
            problems = sorted(p for part in gathered for p in part)
            for _, p in problems:
                print(f"{ds.path}/{p}")
            bad = len(problems)
            if not args.quiet:
                status = "OK" if not bad else f"{bad} bad shard(s)"
                print(f"{ds.path}: {status}: {len(ds.shards)} shards, {len(ds)} scenes, "
                      f"{len(ds.rejected)} rejected")
            if args.crossings:
                print_crossings(ds.path, sorted((r for part in crossed for r in part),
                                                key=lambda r: r["index"]))
        bad = comm.bcast(bad, root=0)
    return collective_exit(comm, 1 if bad else 0)


if __name__ == "__main__":
    sys.exit(main())
