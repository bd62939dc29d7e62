"""`swatch experiment`: the shipped experiment files plan and check, a tiny experiment runs end
to end, and a rerun computes only what changed; a broken file fails before any work."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest
from mpirun import run_swatch

from swatch.cli.experiment import ExperimentError, Plan, grid_names

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "jobs" / "tiny.toml"


@pytest.mark.parametrize("path", sorted((ROOT / "experiments").glob("*.toml")),
                         ids=lambda p: p.stem)
def test_every_shipped_experiment_plans_and_every_step_parses(path, tmp_path):
    """Each committed experiment names datasets, models and reports that hold together, and
    every step's options parse with its command's own parser (train and derive with the
    kind's options), so a typo fails at once rather than after hours of training."""
    plan = Plan(path, tmp_path / "out")
    plan.check()
    stages = {st.stage for st in plan.steps}
    assert {"generate", "train", "evaluate", "report"} <= stages, stages
    names = [st.name for st in plan.steps if st.stage in ("train", "derive")]
    assert len(names) == len(set(names))
    for st in plan.steps:  # every output lands under --out, except the committed reports
        if st.stage != "report":
            assert tmp_path / "out" in st.out.parents, st


def test_sweep_names_follow_the_documented_rule():
    got = grid_names("m", {"hidden": [8, 16], "lr": [1e-3], "bias": [True, False]}, "t")
    assert [n for n, _ in got] == ["m-hidden8-bias", "m-hidden8-no_bias", "m-hidden16-bias",
                                   "m-hidden16-no_bias"]
    got = grid_names("fn-{depth}x{hidden}", {"hidden": [4, 8]}, "t", fixed={"depth": 2})
    assert [n for n, _ in got] == ["fn-2x4", "fn-2x8"]
    with pytest.raises(ExperimentError, match="two models one name"):
        grid_names("m-{hidden}", {"hidden": [8], "depth": [1, 2]}, "t")


def _write(path: Path, body: str) -> Path:
    path.write_text(textwrap.dedent(body))
    return path


BODY = f"""
    [experiment]
    name = "tiny"

    [datasets.train]
    config = "{TINY}"

    [datasets.heldout]
    config = "{TINY}"
    seed = 7
    scenes = 4

    [features.f]
    dataset = "train"
    set = "stencil-k5b1"
    every = 4

    [[models]]
    name = "lin"
    kind = "linear"
    source = "f"
    sweep = {{ alpha = ALPHAS }}

    [[models]]
    name = "spring"
    kind = "spring"
    source = "train"

    [[evaluate]]
    name = "e"
    methods = ["lin-*", "spring", "physics-coarse:2"]
    datasets = ["heldout"]
    steps = 60
    long = 0
    split = "all"

    [[stability]]
    name = "s"
    methods = ["spring"]
    datasets = ["heldout"]
    steps = 400
    energy_steps = 400
    energy_every = 100
    max_scenes = 2
    split = "all"

    [[report]]
    evaluation = "e"
    stability = "s"
    out = "REPORT"
    no_animation = true
"""


def test_a_tiny_experiment_runs_and_a_rerun_does_only_what_changed(tmp_path):
    out, report = tmp_path / "out", tmp_path / "report"
    exp = _write(tmp_path / "exp.toml", BODY.replace("ALPHAS", "[1e-3, 1.0]")
                 .replace("REPORT", str(report)))
    first = run_swatch(0, "experiment", str(exp), "--out", str(out), "--no-progress",
                       timeout=600).stdout
    assert first.count("== swatch train ") == 3, first
    for name in ("lin-alpha0.001", "lin-alpha1", "spring"):
        meta = json.loads((out / "models" / name / "model.json").read_text())
        assert meta["kind"] == ("spring" if name == "spring" else "linear")
        assert (out / "models" / name / ".stage.json").is_file()
    alphas = {json.loads((out / "models" / n / "model.json").read_text())["params"]["alpha"]
              for n in ("lin-alpha0.001", "lin-alpha1")}
    assert alphas == {1e-3, 1.0}
    ev = json.loads((out / "eval" / "e" / "evaluation.json").read_text())
    assert {m["name"] for m in ev["methods"]} >= {"lin-alpha0.001", "lin-alpha1", "spring",
                                                  "physics-coarse:2"}
    st = json.loads((out / "stability" / "s" / "stability.json").read_text())
    assert st["methods"] and st["methods"][0]["name"] == "spring"
    text = (report / "README.md").read_text()
    assert "## Speed against accuracy" in text and "spring" in text
    assert f"swatch experiment {exp}" in text
    stages = [line.split("\t")[0] for line in (out / "timing.tsv").read_text().splitlines()[1:]]
    assert "train-lin-alpha1" in stages and "report-" + str(report) in stages
    # one more swept value: only that model trains; the rest is reused or recomputed cheaply
    mtime = (out / "models" / "lin-alpha1" / "model.json").stat().st_mtime_ns
    _write(exp, BODY.replace("ALPHAS", "[1e-3, 1.0, 10.0]").replace("REPORT", str(report)))
    second = run_swatch(0, "experiment", str(exp), "--out", str(out), "--no-progress",
                        "--stages", "generate", "features", "train", "evaluate",
                        timeout=600).stdout
    assert "== swatch report" not in second
    assert second.count("== swatch train ") == 1 and "lin-alpha10" in second, second
    assert second.count("is up to date") == 3, second
    assert (out / "models" / "lin-alpha1" / "model.json").stat().st_mtime_ns == mtime
    # the same OUT spelled another way (a symlink to it): the same commands, nothing retrains
    link = out.parent / "same-out"
    link.symlink_to(out, target_is_directory=True)
    third = run_swatch(0, "experiment", str(exp), "--out", str(link), "--no-progress",
                       "--stages", "train", timeout=600).stdout
    assert "== swatch train " not in third and third.count("is up to date") == 4, third
    ev = json.loads((out / "eval" / "e" / "evaluation.json").read_text())
    assert "lin-alpha10" in {m["name"] for m in ev["methods"]}


@pytest.mark.parametrize("edit, msg", [
    (("[[models]]\nname = \"spring\"", "[[models]]\nname = \"lin-alpha1\""),
     "a second model 'lin-alpha1'"),
    (("source = \"f\"", "source = \"f\"\nparams = { alphaa = 1 }"),
     "alphaa is not an option of linear"),
    (("source = \"f\"", "source = \"f\"\nparams = { epochs = 3 }"),
     "epochs is not an option of linear (mlp, forcenet, subspace have it)"),
    (("source = \"train\"", "source = \"f\""), "spring trains from a dataset"),
    (("\"lin-*\"", "\"lni-*\""), "lni-*"),
    (("evaluation = \"e\"", "evaluation = \"x\""), "evaluation"),
    (("steps = 60", "stepz = 60"), "--stepz"),
    (("[experiment]", "[experimetn]"), "experimetn"),
])
def test_a_broken_experiment_fails_by_name_before_any_work(tmp_path, edit, msg):
    body = BODY.replace("ALPHAS", "[1e-3, 1.0]").replace("REPORT", str(tmp_path / "r"))
    body = textwrap.dedent(body)
    assert edit[0] in body
    exp = tmp_path / "bad.toml"
    exp.write_text(body.replace(edit[0], edit[1], 1))
    proc = run_swatch(0, "experiment", str(exp), "--out", str(tmp_path / "o"), check=False,
                      timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert msg in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not (tmp_path / "o").exists()


def test_a_stage_stopped_by_a_signal_still_has_its_time_row(tmp_path, monkeypatch):
    """A stage that ends in a stop signal keeps its time in the timing file (the report sums a
    resumed stage's rows), writes no stamp, and the stop reaches the caller."""
    from mpi4py import MPI

    from swatch.cli.stages import STAMP, run_stage
    from swatch.core import signals

    (tmp_path / "stopper_stage.py").write_text(
        "import time\nfrom swatch.core import signals\n"
        "def main(argv):\n    time.sleep(0.2)\n"
        "    raise signals.Preempted('epoch 1 of 2 done', 15)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    timing, out = tmp_path / "timing.tsv", tmp_path / "m"
    with pytest.raises(signals.Preempted, match="epoch 1 of 2 done"):
        run_stage("train", "stopper_stage", ["k", str(tmp_path)], out, MPI.COMM_SELF, timing,
                  label="m")
    rows = [line.split("\t") for line in timing.read_text().splitlines()]
    assert rows[0] == ["stage", "seconds", "finished"] and len(rows) == 2
    assert rows[1][0] == "train-m" and float(rows[1][1]) >= 0.2
    assert not (out / STAMP).exists()
