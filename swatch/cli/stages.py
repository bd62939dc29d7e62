"""One stage of a pipeline or an experiment: a `swatch` command run in this process, on the
same ranks, exactly as a user would type it.

A stage that trains (`train`) or derives a model (`derive`) leaves a stamp in the model
directory (`.stage.json`: its arguments, its source's checksum and the model.json it wrote),
and is skipped while the stamp matches: the same command on the same data is not trained
again. Every other stage resumes by itself (intact shards kept, records reused). A stop signal
between stages ends the run with exit 75 on every rank; the stage's wall time is appended to a
timing file (TSV: stage, seconds, finished) that reports include, a run stopped by a signal's
too, so a stage resumed three times has three rows.
"""

from __future__ import annotations

import importlib
import json
import time
from pathlib import Path

from swatch.core import signals
from swatch.core.atomic import sha256_file, write_json_atomic

STAMP = ".stage.json"
#: stages that write a model directory and are skipped by their stamp
STAMPED = ("train", "derive")


def _source_checksum(source: Path) -> str | None:
    """The checksum of what a model was made from: a feature directory's stats checksum, a
    dataset's dataset.json sha256, or a model's model.json sha256."""
    if (source / "stats.json").is_file():
        return json.loads((source / "stats.json").read_text()).get("checksum")
    for name in ("dataset.json", "model.json"):
        if (source / name).is_file():
            return sha256_file(source / name)
    return None


def stamp_of(argv: list[str], source: Path, model: Path) -> dict | None:
    """What a finished model stage leaves for the rerun (None if the model is missing)."""
    try:
        return {"argv": list(argv), "source_checksum": _source_checksum(source),
                "model_json_sha256": sha256_file(model / "model.json")}
    except (OSError, ValueError, AttributeError):
        return None


def _canonical(argv: list[str]) -> list[str]:
    """The arguments with every existing path resolved: `--out data/x` and `--out
    /abs/data/x` (or a symlinked spelling) name the same directory, and a rerun spelled
    differently is the same command, not a reason to train again."""
    return [str(Path(a).resolve()) if not a.startswith("-") and Path(a).exists() else a
            for a in argv]


def is_done(argv: list[str], source: Path, model: Path) -> bool:
    try:
        old = json.loads((model / STAMP).read_text())
    except (OSError, ValueError):
        return False
    new = stamp_of(argv, source, model)
    if new is None or not isinstance(old, dict) or not isinstance(old.get("argv"), list):
        return False
    same = {k: v for k, v in old.items() if k != "argv"} == \
        {k: v for k, v in new.items() if k != "argv"}
    return same and _canonical(old["argv"]) == _canonical(new["argv"])


def _source_of(stage: str, argv: list[str]) -> Path:
    return Path(argv[1] if stage == "train" else argv[0])


def run_stage(stage: str, module: str, argv: list[str], out: Path, comm, timing: Path | None,
              label: str = "", stamp_argv: list[str] | None = None) -> bool:
    """Run `swatch {stage} {argv}` (its module's `main`); returns False when it was skipped
    as done. Raises `signals.Preempted` on every rank when a stop signal came first."""
    if sig := signals.agreed(comm):
        raise signals.Preempted(f"stopped before {stage} {label}; rerun the same command to "
                                "resume", sig)
    rank = comm.Get_rank()
    stamp_argv = list(argv if stamp_argv is None else stamp_argv)
    if stage in STAMPED:
        done = is_done(stamp_argv, _source_of(stage, argv), out) if rank == 0 else None
        if comm.bcast(done, root=0):
            if rank == 0:
                print(f"\n== {stage} {label}: {out} is up to date (same command and source), "
                      "not made again", flush=True)
            return False
    if rank == 0:
        print(f"\n== swatch {stage} " + " ".join(argv), flush=True)
    t0 = time.perf_counter()
    row = f"{stage}-{label or out.name}"
    try:
        rc = importlib.import_module(module).main(argv)
    except signals.Preempted:  # the stopped run's time counts too: a resumed stage sums them
        if rank == 0:
            _time_row(timing, row, time.perf_counter() - t0)
        raise
    if rc:
        raise RuntimeError(f"stage swatch {stage} {' '.join(argv)} exited {rc}")
    comm.Barrier()
    if rank == 0:
        if stage in STAMPED:
            stamp = stamp_of(stamp_argv, _source_of(stage, argv), out)
            if stamp is not None:
                write_json_atomic(out / STAMP, stamp)
        _time_row(timing, row, time.perf_counter() - t0)
    return True


def _time_row(timing: Path | None, row: str, seconds: float) -> None:
    """Append one run of a stage to the timing file (a stage stopped by a signal and resumed
    has a row per run; the report sums them)."""
    if timing is None:
        return
    timing.parent.mkdir(parents=True, exist_ok=True)
    new = not timing.is_file()
    with open(timing, "a") as f:
        if new:
            f.write("stage\tseconds\tfinished\n")
        f.write(f"{row}\t{seconds:.1f}\t{time.strftime('%Y-%m-%dT%H:%M:%S%z')}\n")
