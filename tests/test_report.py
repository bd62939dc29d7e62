"""`swatch select` and the report's reading of an evaluation, on a constructed evaluation:
the cheapest method meeting the tolerance wins, the runner-up is next, failures and missing
horizons are never counted as meeting it, and "none meets it" is said when none does."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mpirun import run_swatch
from PIL import Image

from swatch.rollout import evaldata, report
from swatch.rollout.evaldata import FAILED, Tolerance
from swatch.rollout.select import select

CK = [1, 10, 100, 1000]


def result(method, scene, cost, errs, stable=1000, reason=None, long=None, ref=1.0):
    return {"method": method, "dataset": "d", "scene": scene, "horizon": 1000,
            "stable_steps": stable, "stop_reason": reason, "compared_every": 1,
            "rel_rmse_at": {str(c): (e if c <= stable else None) for c, e in zip(CK, errs,
                                                                                 strict=True)},
            "long": long, "long_note": "run" if long else "not run",
            "timing": {"cost": cost, "speedup": ref / cost, "reference_cost": ref}}


def scene(i, rows, cols, pin, wind="off"):
    return {"dataset": "d", "index": i, "key": f"d-{i:06d}", "shown": False,
            "params": {"rows": rows, "cols": cols, "n_vertices": rows * cols, "pin": pin,
                       "wind": wind, "wind_speed": 0.0 if wind == "off" else 3.0,
                       "weight_strain": 0.02 + 0.01 * i, "substeps": 1,
                       "substep_over_limit": 0.8}}


def method(name, family, kind="learned", cap=None):
    return {"name": name, "family": family, "kind": kind, "spec": name,
            "capacity": cap or {}, "fingerprint": name}


@pytest.fixture
def ev():
    """Three scenes in two families (20x20 two_corners: scenes 0, 1; 30x10 top_edge: 2).

    physics: exact, cost 1. coarse: cost 0.1, 2% error on family A, 8% on B. fast-mlp: cost
    0.5, 0.5% on scene 0 but unstable on scene 1. spring: cost 2, 0.1% everywhere.
    """
    long = {"horizon": 100000, "stable_steps": 100000, "stop_reason": None,
            "rel_rmse_at": {"100000": 0.0}, "timing": {}}
    res = []
    for i, fam in ((0, "A"), (1, "A"), (2, "B")):
        res.append(result("physics", i, 1.0, [0, 0, 0, 0], long=long))
        e = 0.02 if fam == "A" else 0.08
        res.append(result("physics-coarse:2", i, 0.1, [e / 10, e / 4, e / 2, e]))
        res.append(result("spring", i, 2.0, [1e-4, 5e-4, 1e-3, 1e-3]))
    res.append(result("fast-mlp", 0, 0.5, [1e-4, 1e-3, 3e-3, 5e-3]))
    res.append(result("fast-mlp", 1, 0.5, [1e-4, 0.1, None, None], stable=60,
                      reason="rel_rmse"))
    res.append(result("fast-mlp", 2, 0.5, [1e-4, 1e-3, 3e-3, 5e-3]))
    doc = {"format_version": 1, "settings": {"steps": 1000, "long": 100000,
                                             "long_scenes": None, "frame_every": 20},
           "checkpoints": CK, "long_checkpoints": [100000],
           "datasets": [{"tag": "d", "path": "/x", "sha256": "0", "config_name": "t",
                         "n_scenes_in_dataset": 3, "scenes": [0, 1, 2], "chosen": "test"}],
           "methods": [method("physics", "physics", "physics"),
                       method("physics-coarse:2", "physics-coarse", "physics", {"S": 2}),
                       method("fast-mlp", "mlp", cap={"hidden": 8, "depth": 1,
                                                      "n_weights": 100}),
                       method("spring", "spring", cap={"n_weights": 32})],
           "scenes": [scene(0, 20, 20, "two_corners"), scene(1, 20, 20, "two_corners"),
                      scene(2, 30, 10, "top_edge", "gusty")],
           "results": res, "run": {"ranks": 1, "wall_seconds": 1.0}}
    return evaldata.Evaluation(doc)


def rows_by_family(rows):
    return {r["family"]: r for r in rows}


def test_select_picks_the_cheapest_meeting_the_tolerance(ev):
    rows = rows_by_family(select(ev, Tolerance(0.05, 1000, 1000)))
    a, b = rows["20x20 two_corners off"], rows["30x10 top_edge gusty"]
    # family A: coarse meets 5% on both scenes and is the cheapest; fast-mlp fails scene 1
    assert a["cheapest"]["method"] == "physics-coarse:2" and a["cheapest"]["cost"] == 0.1
    assert a["runner_up"]["method"] == "physics"
    assert "unstable at step 60" in a["failing"]["fast-mlp"]
    # family B: coarse's 8% is over; fast-mlp (0.5) beats physics (1.0) and spring (2.0)
    assert b["cheapest"]["method"] == "fast-mlp" and b["runner_up"]["method"] == "physics"
    assert "rel_rmse at step 1000: 0.08 > 0.05" in b["failing"]["physics-coarse:2"]
    assert b["meeting"] == ["fast-mlp", "physics", "spring"]
    # one scene: fast-mlp's cost is half physics' there, an interval of one point
    assert b["cost_ratio"] == [0.5, 0.5, 0.5]
    assert a["cost_ratio"] == [0.1, 0.1, 0.1]  # coarse / physics on both scenes


def test_select_says_when_none_meets(ev):
    rows = rows_by_family(select(ev, Tolerance(1e-4, 1000, 1000),
                                 methods=["fast-mlp", "spring", "physics-coarse:2"]))
    assert all(r["cheapest"] is None for r in rows.values())
    from swatch.rollout.select import format_table

    text = format_table(list(rows.values()), Tolerance(1e-4, 1000, 1000))
    assert "none meets the tolerance" in text and "no method meets the tolerance on 2 of 2" \
        in text


def _judged(entry: dict, frames_max: float, spread: float, horizon: int | None,
            plaus: dict | None = None) -> dict:
    """The entry with the every-frame and ensemble fields a current evaluation records."""
    e = dict(entry, rel_rmse_max_at={"1000": frames_max}, spread_at={"1000": spread},
             predictability_horizon=horizon, plausibility_at={"1000": plaus})
    return e


def test_select_reads_every_frame_millimetres_and_the_physics_spread(ev):
    """One scene, width 0.5 m: fast-mlp is 0.5% at step 1000 but 3% on a frame before it."""
    for sc in ev.doc["scenes"]:
        sc["params"]["width"] = 0.5
    key = ("fast-mlp", "d", 0)
    ev.results[key] = _judged(ev.results[key], 0.03, 0.02, None)
    a = [("d", 0)]
    pick = lambda tol: evaldata.choose(ev, a, tol, ["fast-mlp"])  # noqa: E731
    assert pick(Tolerance(0.01, 1000, 1000, frames=False))["ranked"]  # 0.5% at the step
    miss = pick(Tolerance(0.01, 1000, 1000))["failing"]["fast-mlp"]  # the 3% frame counts
    assert "rel_rmse up to step 1000: 0.03 > 0.01" in miss
    # in millimetres: 3% of 0.5 m is 15 mm
    assert pick(Tolerance(16, 1000, 1000, "mm"))["ranked"]
    assert "15 mm > 14 mm" in pick(Tolerance(14, 1000, 1000, "mm"))["failing"]["fast-mlp"]
    # within twice the physics' spread (2 x 2% = 4% >= 3%) before the horizon
    assert pick(Tolerance(0.01, 1000, 1000, spread_factor=2))["ranked"]
    assert pick(Tolerance(0.01, 1000, 1000, spread_factor=1))["failing"]
    # past the predictability horizon the bar is plausibility, not the pointwise error
    ok = {"energy_over_spread": 1.5, "strain_over_spread": 0.8, "energy_outside": False}
    ev.results[key] = _judged(ev.results[key], 0.3, 0.02, 400, ok)
    assert pick(Tolerance(0.01, 1000, 1000, spread_factor=2))["ranked"]
    bad = dict(ok, energy_over_spread=5.0)
    ev.results[key] = _judged(ev.results[key], 0.3, 0.02, 400, bad)
    assert "implausible" in pick(Tolerance(0.01, 1000, 1000, spread_factor=2)
                                 )["failing"]["fast-mlp"]
    with pytest.raises(ValueError, match="5mm"):
        evaldata.parse_error("-5mm")
    assert evaldata.parse_error("5mm") == (5.0, "mm") and report.parse_tolerance(
        "5mm:1000@300:spread=2") == Tolerance(5.0, 1000, 300, "mm", True, 2.0)


def test_stability_beyond_the_horizon_needs_a_long_run(ev):
    """Only the reference has a long run here: only it can promise 100,000 stable steps."""
    rows = select(ev, Tolerance(0.5, 100000, 1000))
    assert {r["cheapest"]["method"] for r in rows} == {"physics"}
    assert all(r["runner_up"] is None for r in rows)
    assert "not run to 100000 steps" in rows[0]["failing"]["spring"]


def test_family_keys_and_size_bins(ev):
    rows = select(ev, Tolerance(0.05, 1000), keys=("size",), size_bins=(16, 32))
    assert [r["family"] for r in rows] == ["17-32x1-16", "17-32x17-32"]
    with pytest.raises(ValueError, match="not in the evaluation"):
        select(ev, Tolerance(0.05, 1000), methods=["nope"])


def test_error_at_counts_failures_and_strides():
    e = result("m", 0, 1.0, [1e-3, 1e-2, None, None], stable=50, reason="stretch")
    assert evaldata.error_at(e, 10) == 1e-2
    assert evaldata.error_at(e, 100) == FAILED and evaldata.error_at(e, 1000) == FAILED
    assert evaldata.error_at(e, 5000) == FAILED  # failed: whatever later step is asked
    ok = result("m", 0, 1.0, [1e-3, 1e-2, 2e-2, 3e-2])
    assert evaldata.error_at(ok, 5000) is None  # never run that far
    with pytest.raises(evaldata.EvaluationError, match="not a recorded checkpoint"):
        evaldata.error_at(ok, 7)
    assert evaldata.median([1.0, FAILED, FAILED]) == FAILED
    assert evaldata.median([1.0, 2.0, FAILED]) == 2.0


def test_pareto_front():
    pts = [("ref", 1.0, 0.0), ("coarse", 8.0, 0.02), ("dt", 1.2, 0.09), ("slow", 0.3, 1e-8),
           ("fast-bad", 20.0, 0.3), ("failed", 30.0, float("inf"))]
    assert evaldata.pareto(pts) == ["ref", "coarse", "fast-bad"]


def test_report_on_a_constructed_evaluation(ev, tmp_path):
    """No frames were kept: the charts and tables are still written, and the text says which
    method is on the front at which error, with its failures, and where each fails."""
    drawn = report.write_report(ev, tmp_path, [Tolerance(0.05, 1000)])
    assert "animation" not in drawn
    for name in report.FIGURES:
        with Image.open(tmp_path / name) as im:
            a = np.asarray(im.convert("RGB"), dtype=np.int16)
        assert (np.abs(a - 255).sum(-1) > 30).mean() > 0.02, name
    text = (tmp_path / "README.md").read_text()
    # fast-mlp: 2x at a median 0.5% (its failure on scene 1 counted): on the front
    assert ("`physics` (1x, 0) -> `fast-mlp` (2x, 0.5%, failed on 1/3 scenes) -> "
            "`physics-coarse:2` (10x, 2%)") in text
    assert "Learned model(s) on the front: `fast-mlp`" in text
    # three scenes cannot settle fast-mlp against the coarse grid (better on 2, failed on 1)
    assert ("`fast-mlp`, scene by scene: not resolved against `physics-coarse:2` with 3 "
            "scenes (more accurate on 67% of 3 scenes") in text
    assert "## How sure" in text and "| `fast-mlp` | `physics-coarse:2` | 3 | 67% [" in text
    assert "`fast-mlp`: left the bounds on 1/3 scenes within 1000 steps (1 rel_rmse" in text
    # the records travel with the report: the folder is an evaluation select can read
    assert f"[`{evaldata.RECORDS_FILE}`]" in text
    again = evaldata.load(tmp_path)
    assert again.doc == ev.doc and again.path.name == evaldata.RECORDS_FILE
    assert select(again, Tolerance(0.05, 1000)) == select(ev, Tolerance(0.05, 1000))


def test_a_report_carries_the_weights_of_the_models_on_its_front(ev, tmp_path):
    """fast-mlp is on the front: its directory is copied whole; a big one is only listed."""
    out = tmp_path / "run"
    model = out / "models" / "fast-mlp"
    model.mkdir(parents=True)
    (model / "model.json").write_text(json.dumps(
        {"kind": "mlp", "dataset": str(out / "data" / "train"),
         "source": {"path": str(out / "data" / "train")}, "other": "/elsewhere/x"}))
    (model / "weights.pt").write_bytes(b"w" * 1000)
    (model / ".stage.json").write_text(json.dumps({"argv": [str(out)]}))
    ev.methods["fast-mlp"]["spec"] = str(model)
    report.write_report(ev, tmp_path / "r", [Tolerance(0.05, 1000)], draw=False)
    copied = tmp_path / "r" / "models" / "fast-mlp"
    assert (copied / "weights.pt").read_bytes() == b"w" * 1000
    # portable: no run bookkeeping, paths under the run's OUT relative to it
    assert not (copied / ".stage.json").exists()
    assert json.loads((copied / "model.json").read_text()) == {
        "kind": "mlp", "dataset": "data/train", "source": {"path": "data/train"},
        "other": "/elsewhere/x"}
    assert "[`models/fast-mlp/`](models/fast-mlp/model.json)" in (
        tmp_path / "r" / "README.md").read_text()
    from swatch.rollout import report_weights

    lines = report_weights.publish(ev, tmp_path / "r2", ["fast-mlp"], limit=100)
    assert "publish it as a release artifact" in lines[0]
    assert not (tmp_path / "r2" / "models").exists()


def test_report_says_when_nothing_learned_beats_the_physics(ev, tmp_path):
    for r in ev.doc["results"]:
        if r["method"] == "fast-mlp":
            r["timing"].update(cost=3.0, speedup=1 / 3)
    report.write_report(evaldata.Evaluation(ev.doc), tmp_path, [Tolerance(0.05, 1000)],
                        draw=False)
    text = (tmp_path / "README.md").read_text()
    assert "`physics` (1x, 0) -> `physics-coarse:2` (10x, 2%)." in text
    assert "No learned model is on the front: nothing learned beats the physics" in text


def test_select_cli_json(ev, tmp_path):
    (tmp_path / "evaluation.json").write_text(json.dumps(ev.doc))
    proc = run_swatch(0, "select", str(tmp_path), "--max-error", "0.05", "--min-stable",
                      "1000", "--json", timeout=120)
    out = json.loads(proc.stdout)
    assert out["tolerance"] == {"max_error": 0.05, "unit": "rel", "min_stable": 1000,
                                "at": 1000, "frames": True, "spread_factor": None}
    assert {r["family"]: r["cheapest"]["method"] for r in out["families"]} == {
        "20x20 two_corners off": "physics-coarse:2", "30x10 top_edge gusty": "fast-mlp"}
    bad = run_swatch(0, "select", str(tmp_path / "nope"), "--max-error", "0.05",
                     "--min-stable", "10", check=False, timeout=120)
    assert bad.returncode != 0
    assert bad.stderr.strip().startswith("swatch select: error:") and \
        len(bad.stderr.strip().splitlines()) == 1


def test_report_bad_input_one_line(ev, tmp_path):
    (tmp_path / "evaluation.json").write_text(json.dumps(ev.doc))
    for args, match in (([str(tmp_path / "nope"), "--out", str(tmp_path / "r")], "not found"),
                        ([str(tmp_path), "--out", str(tmp_path / "r"), "--tolerance", "0.1"],
                         "E:N or E:N@AT"),
                        ([str(tmp_path), "--out", str(tmp_path / "r"), "--tolerance",
                          "0.1:10@7"], "not a recorded checkpoint")):
        proc = run_swatch(0, "report", *args, check=False, timeout=120)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode != 0 and len(lines) == 1, proc.stderr
        assert lines[0].startswith("swatch report: error:") and match in lines[0]
        assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------------------- newer fields
def with_new_fields(ev):
    """The fixture's records with the fields the output-rate judge adds: spring's mm at 50
    steps is 1, 2, 7 on its three scenes (median 2), its cost at the output rate 3.0."""
    for r in ev.doc["results"]:
        i = r["scene"]
        r.update(fps=60.0, rel_rmse_max_at={"1000": 0.004 * (i + 1)},
                 mm={"at_50": [1.0, 2.0, 7.0][i], "at_1s": 0.5, "rollout": 0.25,
                     "max_vertex": None if r["method"] == "fast-mlp" else 9.0},
                 spread_at={"1000": 0.01}, error_over_spread_at={"1000": 3.0},
                 predictability_horizon=400 + 100 * i,
                 bar={"tolerance": 0.01, "spread_factor": 2.0},
                 bar_at={"1000": i != 1} if r["method"] == "spring" else {})
        r["timing"].update(cost_output=3.0 if r["method"] == "spring" else r["timing"]["cost"],
                           speedup_output=r["timing"]["speedup"])
    return evaldata.Evaluation(ev.doc)


def table_row(lines, name):
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    row = next(ln for ln in lines if ln.startswith(f"| `{name}`"))
    return dict(zip(head, (c.strip() for c in row.strip("|").split("|")), strict=True))


def test_method_table_shows_the_new_fields_where_present(ev):
    old = report.method_table(ev, "d")
    assert len(old[0].strip("|").split("|")) == 9  # older records: the table as it was
    new = with_new_fields(ev)
    row = table_row(report.method_table(new, "d"), "spring")
    assert row["mm @50 (median)"] == "2"  # the median of the records' 1, 2, 7
    assert row["mm @1 s (median)"] == "0.5" and row["mm rollout RMS (median)"] == "0.25"
    assert row["mm worst vertex (median)"] == "9"
    assert row["max rel_rmse over frames to 1000 (median)"] == "0.8%"  # 0.004, 0.008, 0.012
    assert row["cost at output rate CPU s/s (median) [speedup]"].startswith("3 [")
    assert row["rel_rmse / spread @1000 (median)"] == "3"
    bar = "meets the bar @1000: rel_rmse <= max(1%, 2 s), plausible past the horizon (scenes)"
    assert row[bar] == "2/3"  # scenes 0 and 2 meet it, scene 1 does not
    assert table_row(report.method_table(new, "d"), "physics-coarse:2")[bar] == "-"
    mlp = table_row(report.method_table(new, "d"), "fast-mlp")
    assert mlp["mm worst vertex (median)"] == "-"  # null where the rollout stopped first
    assert mlp["max rel_rmse over frames to 1000 (median)"] == "1.2%"  # scene 1 failed


def test_report_text_reads_the_rate_and_the_predictability_horizon(ev, tmp_path):
    new = with_new_fields(ev)
    for r in new.doc["results"]:  # at the output rate fast-mlp is slower than the physics
        if r["method"] == "fast-mlp":
            r["timing"]["speedup_output"] = 0.5
    report.write_report(evaldata.Evaluation(new.doc), tmp_path, [Tolerance(0.05, 1000)],
                        draw=False)
    text = (tmp_path / "README.md").read_text()
    assert "judged at the output rate (60 fps)" in text
    assert "predictability horizon is recorded on 3 of 3 scenes: median 500 steps" in text
    assert ("Pareto front of median speedup at the output rate against median rel_rmse at "
            "step 1000 is `physics` (1x, 0) -> `physics-coarse:2` (10x, 2%)") in text


def many_scenes(n):
    """An evaluation of `n` scenes, the reference and one learned model."""
    res = []
    for i in range(n):
        res.append(result("physics", i, 1.0, [0, 0, 0, 0]))
        res.append(result("m", i, 0.5, [1e-4, 1e-3, 2e-3, 4e-3]))
    doc = {"format_version": 1, "settings": {"steps": 1000, "long": None, "frame_every": 20},
           "checkpoints": CK, "long_checkpoints": [],
           "datasets": [{"tag": "d", "path": "/x", "sha256": "0", "config_name": "t",
                         "n_scenes_in_dataset": n, "scenes": list(range(n)),
                         "chosen": "test"}],
           "methods": [method("physics", "physics", "physics"),
                       method("m", "mlp", cap={"n_weights": 10})],
           "scenes": [scene(i, 10 + i, 10 + 2 * i, "two_corners") for i in range(n)],
           "results": res, "run": {"ranks": 1, "wall_seconds": 1.0}}
    return evaldata.Evaluation(doc)


@pytest.mark.parametrize("n, warned", [(1, True), (7, True), (8, False), (12, False)])
def test_small_sample_warning_at_the_top(tmp_path, n, warned):
    report.write_report(many_scenes(n), tmp_path, [Tolerance(0.05, 1000)], draw=False)
    head = (tmp_path / "README.md").read_text().split("## What it shows")[0]
    assert ("**Small sample: " in head) == warned
    if warned:
        noun = "scene" if n == 1 else "scenes"
        assert f"**Small sample: {n} {noun} in `d`.**" in head and "fewer than 8" in head


# ---------------------------------------------------------------------------- figures
def crowded(k=12):
    """k learned models at nearly one point (speedup ~1, error ~1e-3): labels must part."""
    ev = many_scenes(3)
    for j in range(k):
        name = f"learned-{j}"
        ev.doc["methods"].append(method(name, f"fam{j}", cap={"n_weights": 10 + j}))
        for i in range(3):
            ev.doc["results"].append(result(name, i, 1.0 + 0.01 * j,
                                             [1e-4, 1e-3, 2e-3, 1e-3 * (1 + 0.01 * j)]))
    return evaldata.Evaluation(ev.doc)


def test_speed_accuracy_labels_do_not_overlap(tmp_path):
    from swatch.rollout import figures

    drawn = figures.speed_accuracy(crowded(), tmp_path / "s.png")
    top = drawn["label_boxes"][0]
    assert len(top) == 14  # every method labelled with its number
    for a in range(len(top)):
        for b in range(a + 1, len(top)):
            p, q = top[a], top[b]
            assert not (p[0] < q[2] and q[0] < p[2] and p[1] < q[3] and q[1] < p[3]), (a, b)


def test_error_vs_step_panels_hold_at_most_8_distinct_colours(tmp_path):
    import matplotlib.pyplot as plt

    from swatch.rollout import figures

    ev = crowded(11)
    groups = figures.step_groups(ev)
    assert [len(g[1]) for g in groups] == [6, 6]  # 12 learned models in two panels
    fig, ax = plt.subplots()
    figures._step_series(ax, ev, "d", groups[0][1])
    colours = [ln.get_color() for ln in ax.get_lines()]
    plt.close(fig)
    assert len(colours) == 6 and len(set(colours)) == 6
    assert figures.error_vs_step(ev, tmp_path / "e.png")["panels"] == [g[1] for g in groups]


def test_cost_fit_only_where_sizes_span(ev, tmp_path):
    from swatch.rollout import figures_cost

    assert figures_cost.power_fit(np.array([300.0, 400, 400]), np.array([1.0, 2, 2])) is None
    p = figures_cost.power_fit(np.array([100.0, 400, 1600]), np.array([1.0, 4, 16]))
    assert p is not None and abs(p[0] - 1.0) < 1e-9
    # the fixture's sizes (300 and 400 vertices) are too close: no fit is claimed
    assert figures_cost.cost_vs_vertices(ev, tmp_path / "c.png")["fits"] == 0
    assert figures_cost.cost_vs_vertices(many_scenes(8), tmp_path / "c.png")["fits"] == 2


def test_learned_against_the_best_physics_at_no_more_cost(ev, tmp_path):
    from swatch.rollout import figures_cost

    cost = evaldata.cost_of
    # spring (cost 2) on scene 2: the reference aside, coarse (cost 0.1, 8%) is the best
    assert figures_cost.best_physics(ev, ("d", 2), 2.0, 1000, cost) == ("physics-coarse:2",
                                                                        0.08)
    assert figures_cost.best_physics(ev, ("d", 2), 0.05, 1000, cost) is None
    drawn = figures_cost.learned_vs_physics(ev, tmp_path / "l.png")
    # fast-mlp: below on scenes 0 and 2, its failure on scene 1 above; spring below on all
    assert drawn == {"points": 6, "below": 5}


def test_capacity_units_apart_and_one_colour_scale(ev, tmp_path):
    from swatch.rollout import figures_cost, figures_maps

    ev.doc["methods"].append(method("forest", "forest", cap={"trees": 4, "max_depth": 6}))
    ev.doc["results"] += [result("forest", i, 3.0, [1e-3, 1e-2, 2e-2, 3e-2]) for i in range(3)]
    ev = evaldata.Evaluation(ev.doc)
    assert figures_cost.capacity_sweep(ev, tmp_path / "k.png")["units"] == ["leaves",
                                                                             "weights"]
    short = many_scenes(2)
    for e in (ev, short):  # a long-run evaluation and one without: the same scale
        out = figures_maps.stability_maps(e, tmp_path / "a.png", tmp_path / "b.png")
        assert out["scale"] == (1, figures_maps.STEPS_TOP)


def test_a_one_scene_report_draws_every_figure_and_warns(tmp_path):
    """The main job's tiny run evaluates one scene: every figure is still drawn, no fit is
    claimed, and the README says at its top that its statistics rest on 1 scene."""
    drawn = report.write_report(many_scenes(1), tmp_path, [Tolerance(0.05, 1000)])
    assert all((tmp_path / name).is_file() for name in report.FIGURES)
    assert drawn["cost_vs_vertices"]["fits"] == 0
    text = (tmp_path / "README.md").read_text()
    assert text.splitlines()[2].startswith("> **Small sample: 1 scene in `d`.**")
    assert "0 of 2 methods have a fit" in text


def test_the_reference_alone_still_draws(tmp_path):
    ev = many_scenes(2)
    ev.doc["methods"] = ev.doc["methods"][:1]
    ev.doc["results"] = [r for r in ev.doc["results"] if r["method"] == "physics"]
    report.write_report(evaldata.Evaluation(ev.doc), tmp_path, [Tolerance(0.05, 1000)])
    assert all((tmp_path / name).is_file() for name in report.FIGURES)


# ---------------------------------------------------------------------------- against time
K = 10  # the synthetic reduced model's key frames: exact on them, off between


def with_frames(ev, methods=None):
    """The fixture with `rel_rmse_frames` at 60 fps to step 1000 on every record (or only
    `methods`'): `sub` (a reduced model, K steps a key frame) is exact at multiples of K and
    2% off between, so its checkpoints at 10, 100, 1000 read 0 while a viewer sees 2%."""
    from swatch.rollout.metrics import output_steps

    ev.doc["methods"].append(method("sub", "subspace", cap={"n_weights": 50, "K": K}))
    ev.doc["results"] += [result("sub", i, 0.2, [0.02, 0.0, 0.0, 0.0]) for i in range(3)]
    steps = output_steps(1000, 0.001, 60).tolist()
    for r in ev.doc["results"]:
        if methods is not None and r["method"] not in methods:
            continue
        stop = r["stable_steps"]
        kept = [s for s in steps if s <= stop]
        if r["method"] == "sub":
            vals = [0.0 if s % K == 0 else 0.02 for s in kept]
        elif r["method"] == "physics":
            vals = [0.0] * len(kept)
        else:
            vals = [r["rel_rmse_at"]["1"] * (1 + s / 10) for s in kept]
        r.update(fps=60.0, rel_rmse_frames={"steps": kept, "values": vals})
    for s in ev.doc["scenes"]:
        s["params"]["dt"] = 0.001
    return evaldata.Evaluation(ev.doc)


def ink(path) -> float:
    """The share of a PNG's pixels that are not (near) white."""
    with Image.open(path) as im:
        a = np.asarray(im.convert("RGB"), dtype=np.int16)
    return float((np.abs(a - 255).sum(-1) > 30).mean())


def test_error_vs_time_draws_the_saw_tooth_a_viewer_sees(ev, tmp_path):
    from swatch.rollout import figures_time

    new = with_frames(ev)
    assert figures_time.time_scenes(new) == [("d", 0)]  # the median-size scene (400 vertices)
    new.scenes[("d", 2)]["shown"] = True
    assert figures_time.time_scenes(new) == [("d", 2)]  # the one the report shows
    new.scenes[("d", 2)]["shown"] = False
    steps, vals = figures_time.frame_series(new.entry("sub", ("d", 0)))
    assert steps[:4] == [17, 33, 50, 67] and vals[2] == 0.0 and vals[0] == 0.02
    got = figures_time.error_vs_time(new, tmp_path / "error_vs_time.png")
    # learned: fast-mlp, spring, sub; physics: coarse (the reference, exact, not drawn)
    assert got["scenes"] == [("d", 0)] and got["curves"] == 4
    assert got["panels"] == [["fast-mlp", "spring", "sub"], ["physics-coarse:2"]]
    assert ink(tmp_path / "error_vs_time.png") > 0.02
    report.write_report(new, tmp_path, [Tolerance(0.05, 1000)], draw=False)
    text = (tmp_path / "README.md").read_text()
    assert "![error against time](error_vs_time.png)" in text
    assert "d-000000 (median size)), rel_rmse at every frame a viewer gets" in text


def test_error_vs_time_reads_the_frames_not_the_checkpoints(ev):
    """The checkpoints of `sub` read 0; the frames between its key frames are 2% off."""
    import matplotlib.pyplot as plt

    from swatch.rollout import figures_time

    new = with_frames(ev)
    fig, ax = plt.subplots()
    assert figures_time._time_panel(ax, new, ("d", 0), ["sub"], 1000) == 1
    line = ax.get_lines()[0]
    y = np.asarray(line.get_ydata())
    plt.close(fig)
    assert y.max() == 0.02 and 0 < y.min() == pytest.approx(0.002)  # 0 drawn at a tenth
    assert (y == 0.02).sum() > (y < 0.02).sum() > 5  # mostly off, exact every 50 steps


def test_error_vs_time_skipped_on_older_records(ev, tmp_path):
    from swatch.rollout import figures_time

    assert figures_time.error_vs_time(ev, tmp_path / "e.png") is None
    assert not (tmp_path / "e.png").exists()
    report.write_report(ev, tmp_path, [Tolerance(0.05, 1000)], draw=False)
    text = (tmp_path / "README.md").read_text()
    assert "`error_vs_time.png` is not drawn: no record carries `rel_rmse_frames`" in text
    assert "](error_vs_time.png)" not in text
    # a mix (older records reused beside newer ones): drawn, the others named in the legend
    mixed = with_frames(ev, methods={"sub"})
    assert figures_time.error_vs_time(mixed, tmp_path / "e.png")["curves"] == 1
    report.write_report(mixed, tmp_path, [Tolerance(0.05, 1000)], draw=False)
    assert "](error_vs_time.png)" in (tmp_path / "README.md").read_text()


# ---------------------------------------------------------------------------- energy
def test_thinned_keeps_evenly_spaced_samples_and_the_last():
    from swatch.rollout.stability import Thinned

    t = Thinned(limit=100)
    for k in range(1, 1001):
        t.add(10 * k, float(k))
    s = t.series()
    assert len(s["steps"]) <= 100 and s["steps"][-1] == 10000
    gaps = np.diff(s["steps"][:-1])
    assert len(set(gaps)) == 1 and s["steps"][0] == 10
    few = Thinned(limit=100)
    for k in range(1, 8):
        few.add(k, k)
    assert few.series() == {"steps": list(range(1, 8)), "values": [float(k) for k in
                                                                   range(1, 8)]}


@pytest.fixture(scope="module")
def stab(tmp_path_factory):
    """A tiny `swatch stability` of the physics on two scenes: 600 steps, energy every 50."""
    from swatch.cli.stability import main
    from swatch.factory.config import load_config
    from swatch.factory.sampler import sample_scene
    from swatch.factory.shards import write_dummy_dataset

    cfg = load_config({"name": "e", "n_scenes": 2, "seed": 1,
                       "grid": {"rows": 6, "cols": 6, "spacing": 0.03},
                       "pin": {"modes": ["two_corners"]}, "wind": {"modes": ["gusty"]},
                       "sphere": {"probability": 0.0}, "ground": {"probability": 0.0},
                       "time": {"n_steps": 100, "save_every": 5}})
    root = tmp_path_factory.mktemp("stab")
    ds = write_dummy_dataset(root / "data", [sample_scene(cfg, cfg.seed, i) for i in (0, 1)])
    out = root / "s"
    assert main(["physics", "--dataset", str(ds.path), "--out", str(out), "--steps", "600",
                 "--scenes", "0", "1", "--energy-steps", "300", "--energy-every", "50",
                 "--no-progress"]) == 0
    return json.loads((out / "stability.json").read_text())


def test_stability_records_keep_the_energy_series(stab):
    for r in stab["results"]:
        s = r["energy"]["series"]
        assert s["steps"] == list(range(50, 601, 50)) and r["dt"] == 0.001
        assert min(s["values"]) == r["energy"]["min"] and max(s["values"]) == r["energy"]["max"]


def test_energy_vs_time_draws_with_the_physics_band(ev, stab, tmp_path, monkeypatch):
    """write_report draws the energy chart and links it under the stability table;
    error_vs_time (records without frames) is skipped and a stale copy removed. (The other
    charts, drawn by the tests above, are stubbed out here to keep this test quick.)"""
    import copy

    from swatch.rollout import figures, figures_cost, figures_maps, figures_time

    for mod, names in ((figures, ("speed_accuracy", "error_vs_step")),
                       (figures_maps, ("stability_maps",)),
                       (figures_cost, ("capacity_sweep", "cost_vs_vertices",
                                       "learned_vs_physics"))):
        for name in names:
            monkeypatch.setattr(mod, name, lambda *a, **k: {})
    (tmp_path / "error_vs_time.png").write_bytes(b"stale")
    drawn = report.write_report(ev, tmp_path, [Tolerance(0.05, 1000)], animation=False,
                                stability=stab)
    got = drawn["energy_vs_time"]
    assert got["curves"] == 2 and got["panels"] == 2 and got["unit"] == "s"
    assert not got["log_time"]  # 0.05 to 0.6 s: not two decades
    assert ink(tmp_path / "energy_vs_time.png") > 0.02
    assert "error_vs_time" not in drawn and not (tmp_path / "error_vs_time.png").exists()
    text = (tmp_path / "README.md").read_text()
    assert "![energy against time](energy_vs_time.png)" in text.split("## Without the truth")[1]
    # older stability records (no series): no curve, the README says why
    old = copy.deepcopy(stab)
    for r in old["results"]:
        del r["energy"]["series"]
    assert figures_time.energy_vs_time(old, tmp_path / "x.png") is None
    report.write_report(ev, tmp_path, [Tolerance(0.05, 1000)], draw=False, stability=old)
    text = (tmp_path / "README.md").read_text()
    assert "`energy_vs_time.png` is not drawn: the stability records carry no energy " \
        "series" in text and "](energy_vs_time.png)" not in text
