"""`swatch pipeline JOB.toml --out DIR`: every stage from one job config, on the same ranks.

Stages run in order in one process per rank (generate -> features -> train -> rollout ->
report), each through its own `main(argv)`, so a pipeline run is exactly the sequence of
commands a user could type, and each stage's resume logic applies: rerunning a killed pipeline
redoes only what is missing. Output layout: `DIR/data`, `DIR/feats`, `DIR/models/<name>`,
`DIR/rollouts/<name>`, `DIR/report`.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from swatch.mpi import abort_on_error, world

STAGES = ("generate", "features", "train", "rollout", "report")


class JobError(ValueError):
    """A job config is invalid; the message names the key."""


@dataclass(frozen=True)
class TrainSpec:
    name: str
    model: str
    args: tuple[str, ...] = ()


@dataclass(frozen=True)
class Job:
    """A parsed pipeline job. Paths are relative to the job file's directory's parent."""

    dataset_config: str
    generate_args: tuple[str, ...] = ()
    features_args: tuple[str, ...] = ()
    train: tuple[TrainSpec, ...] = ()
    rollout_args: tuple[str, ...] = ()
    report_args: tuple[str, ...] | None = None
    stages: tuple[str, ...] = field(default=STAGES)


def _args(section: dict, key: str) -> tuple[str, ...]:
    """Turn a table of options into CLI arguments: `{every = 2, force = true}` -> `--every 2
    --force`; lists become repeated values."""
    out: list[str] = []
    for k, v in section.items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            if v:
                out.append(flag)
        elif isinstance(v, list):
            out += [flag, *map(str, v)]
        elif isinstance(v, (int, float, str)):
            out += [flag, str(v)]
        else:
            raise JobError(f"{key}.{k}: unsupported value {v!r}")
    return tuple(out)


def load_job(path: str | Path) -> Job:
    """Parse and check a job TOML; unknown sections or keys are refused by name."""
    with open(path, "rb") as f:
        d = tomllib.load(f)
    unknown = set(d) - set(STAGES)
    if unknown:
        raise JobError(f"{path}: unknown section(s) {sorted(unknown)}; expected {STAGES}")
    if "report" in d and importlib.util.find_spec("rollout.report") is None:
        raise JobError(f"{path}: [report]: this version of swatch has no report stage "
                       "(rollout/report.py); remove the section")
    gen = dict(d.get("generate", {}))
    if "config" not in gen:
        raise JobError(f"{path}: generate.config (the dataset config TOML) is required")
    cfg = str(gen.pop("config"))
    trains = []
    for i, t in enumerate(d.get("train", [])):
        t = dict(t)
        for req in ("name", "model"):
            if req not in t:
                raise JobError(f"{path}: train[{i}].{req} is required")
        name, model = str(t.pop("name")), str(t.pop("model"))
        trains.append(TrainSpec(name, model, _args(t, f"train[{i}]")))
    names = [t.name for t in trains]
    if len(set(names)) != len(names):
        raise JobError(f"{path}: train names must be unique, got {names}")
    stages = tuple(s for s in STAGES if s in d or s == "generate")
    return Job(dataset_config=cfg, generate_args=_args(gen, "generate"),
               features_args=_args(d.get("features", {}), "features"), train=tuple(trains),
               rollout_args=_args(d.get("rollout", {}), "rollout"),
               report_args=_args(d["report"], "report") if "report" in d else None,
               stages=stages)


def _run(module: str, argv: list[str], comm) -> None:
    if comm.Get_rank() == 0:
        from swatch.cli import COMMANDS

        name = next((n for n, (m, _) in COMMANDS.items() if m == module), module)
        print(f"\n== swatch {name} " + " ".join(argv), flush=True)
    rc = importlib.import_module(module).main(argv)
    if rc:
        raise RuntimeError(f"stage {module} {' '.join(argv)} exited {rc}")
    comm.Barrier()


def run_job(job: Job, out: Path, comm, stages: tuple[str, ...] | None = None) -> None:
    """Run the job's stages (or the given subset) into `out`."""
    todo = stages or job.stages
    data, feats = out / "data", out / "feats"
    t0 = time.perf_counter()
    if "generate" in todo:
        _run("factory.generate", [job.dataset_config, "--out", str(data),
                                  *job.generate_args], comm)
    if "features" in todo:
        _run("learn.dataset", [str(data), "--out", str(feats), *job.features_args], comm)
    if "train" in todo:
        for t in job.train:
            # the source dataset, for the stages that relabel with the physics (noise,
            # pushforward, DAgger) and for the spring law, which reads states directly
            extra = [] if "--dataset" in t.args else ["--dataset", str(data)]
            _run("swatch.train_cmd", [str(feats), "--model", t.model, "--out",
                                      str(out / "models" / t.name), *t.args, *extra], comm)
    if "rollout" in todo:
        for t in job.train:
            _run("rollout.cli", [str(out / "models" / t.name), "--dataset", str(data),
                                 "--out", str(out / "rollouts" / t.name), *job.rollout_args],
                 comm)
    if "report" in todo and job.report_args is not None:
        _run("rollout.report", ["--runs", str(out), "--out", str(out / "report"),
                                *job.report_args], comm)
    if comm.Get_rank() == 0:
        print(f"\npipeline done in {time.perf_counter() - t0:.1f} s: {out}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="swatch pipeline", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: mpiexec -n 2 swatch pipeline jobs/main.toml --out out/main")
    ap.add_argument("job", help="pipeline job (TOML), e.g. jobs/main.toml")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--stages", nargs="+", choices=STAGES,
                    help="run only these stages (default: all in the job)")
    a = ap.parse_args(argv)
    comm = world()
    try:
        job = load_job(a.job)
    except (JobError, OSError, tomllib.TOMLDecodeError) as e:
        if comm.Get_rank() == 0:
            print(f"swatch pipeline: {e}", file=sys.stderr)
        return 2
    with abort_on_error(comm):
        run_job(job, Path(a.out), comm, tuple(a.stages) if a.stages else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
