"""The report's charts from an evaluation (matplotlib, Agg): one function per PNG.

Every function takes an `evaldata.Evaluation` and an output path, draws one figure with
labelled axes (units) and a legend, saves it, and returns a short description of what it
plotted (counts the tests check and the report's captions use). Failures are drawn, never
dropped: a method whose median error at step 1000 is a failure sits above the failure line
at its median speedup, marked with an X.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.text import Text  # noqa: E402
from matplotlib.ticker import FuncFormatter, NullFormatter  # noqa: E402

from swatch.rollout import evaldata  # noqa: E402
from swatch.rollout.evaldata import FAILED, Evaluation  # noqa: E402
from swatch.rollout.labels import place as place_labels  # noqa: E402
from swatch.rollout.metrics import RMSE_LIMIT  # noqa: E402

DPI = 110
#: the speed-accuracy zoom shows methods up to this multiple of the front's largest error
ZOOM = 1.6
#: where failed methods are drawn on error axes (above the failure bound)
FAIL_Y = 1.2
LEARNED = ["#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f",
           "#1f77b4", "#ff7f0e", "#2ca02c", "#ff9896", "#c5b0d5", "#c49c94", "#9edae5"]
LEARNED_MARKERS = ["^", "v", "P", "*", "h", "<", ">", "p", "8", "d", "H", "^", "v", "P"]


def _sweep_key(family: str) -> str | None:
    """The capacity key a physics baseline family sweeps (`physics-dt`, `physics-coarse` and
    their variants with a changed option, `physics-coarse-bend-kept`), else None."""
    for base, key in (("physics-dt", "F"), ("physics-coarse", "S")):
        if family == base or family.startswith(base + "-"):
            return key
    return None


def style(ev: Evaluation) -> dict[str, dict]:
    """A colour and marker per method, stable across figures: the reference black, the
    physics with a perturbed stiffness grey, the larger-dt baselines oranges, the coarse ones
    blues (a variant with a changed option another marker), learned models their own."""
    out, k = {}, 0
    for name in ev.method_names:
        m = ev.methods[name]
        fam, cap = m["family"], m.get("capacity") or {}
        key = _sweep_key(fam)
        if fam == "physics":
            out[name] = {"color": "black", "marker": "o"}
        elif fam == "physics-stiff":
            out[name] = {"color": "0.55", "marker": "h"}
        elif key == "F":
            f = cap.get("F", 2)
            out[name] = {"color": plt.cm.Oranges(0.45 + 0.12 * min(f, 5)),
                         "marker": "s" if fam == "physics-dt" else "p"}
        elif key == "S":
            s = cap.get("S", 2)
            out[name] = {"color": plt.cm.Blues(0.45 + 0.12 * min(s, 5)),
                         "marker": "D" if fam == "physics-coarse" else "d"}
        else:
            out[name] = {"color": LEARNED[k % len(LEARNED)],
                         "marker": LEARNED_MARKERS[k % len(LEARNED_MARKERS)]}
            k += 1
    return out


def _dataset_title(ev: Evaluation, tag: str) -> str:
    d = next(x for x in ev.doc["datasets"] if x["tag"] == tag)
    n = len(d["scenes"])
    return f"{tag}: {n} held-out scene{'s' if n != 1 else ''}"


def _save(fig, path: Path, tight: bool = True) -> None:
    """Save at DPI; `tight`: crop to what is drawn (legends outside the axes stay whole)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight" if tight else None)
    plt.close(fig)


def _chains(ev: Evaluation) -> list[list[str]]:
    """The physics baselines as lines: reference -> dt:2 -> dt:3 ..., reference -> coarse:2
    ..., one line per family (a coarse grid with another bending rule is its own line)."""
    out = []
    fams = sorted({ev.methods[n]["family"] for n in ev.method_names
                   if _sweep_key(ev.methods[n]["family"])},
                  key=lambda f: (_sweep_key(f) != "F", f))  # larger dt first, as before
    for fam in fams:
        key = _sweep_key(fam)
        members = sorted((ev.methods[n]["capacity"].get(key, 0), n) for n in ev.method_names
                         if ev.methods[n]["family"] == fam)
        if members:
            out.append((["physics"] if "physics" in ev.methods else [])
                       + [n for _, n in members])
    return out


# ---------------------------------------------------------------------------- 1
def _y_of(floor: float):
    """A summary's plotted error: the median, at least `floor`; FAIL_Y for a failure."""
    def y_of(s: dict) -> float:
        e = s["error_median"]
        if e is None or e == FAILED:
            return FAIL_Y
        return max(e, floor)
    return y_of


def numbers(ev: Evaluation) -> dict[str, int]:
    """One number per method for every figure's point labels (the evaluation's order)."""
    return {n: k + 1 for k, n in enumerate(ev.method_names)}


def speed_label(ev: Evaluation, output: bool) -> str:
    """The speedup axis' label, saying which cost it divides."""
    if not output:
        return "speedup over the reference solver (median over scenes; cost of every step)"
    fps = {evaldata.fps_of(r) for r in ev.doc["results"]} - {None}
    rate = ("every step" if fps == {0.0} else
            f"{', '.join(f'{f:g}' for f in sorted(fps))} fps" if fps else "the output rate")
    return (f"speedup over the reference solver at the output rate ({rate}; frame decodes "
            "paid), median over scenes")


def _speed_ticks(ax) -> None:
    """Speedup ticks as plain numbers with an x (0.1x, 1x, 10x); the minor ones labelled
    only when the axis spans less than a decade."""
    fmt = FuncFormatter(lambda v, _: f"{v:g}x")
    ax.xaxis.set_major_formatter(fmt)
    lo, hi = ax.get_xlim()
    ax.xaxis.set_minor_formatter(fmt if hi / lo < 10 else NullFormatter())
    ax.tick_params(axis="x", which="minor", labelsize=7)


def _method_point(ax, name: str, s: dict, x: float, y: float, floor: float, sty: dict,
                  no: int) -> str:
    """Draw one method's marker (and quartile bars) at (x, y); returns its legend label."""
    if y >= FAIL_Y:
        ax.scatter([x], [y], marker="X", s=110, color=sty["color"], edgecolor="black",
                   linewidth=0.6, zorder=4)
        return f"{no}  {name}: failed (median stable {s['stable_steps_median']:.0f} steps)"
    lo = max(s["error_q25"] or y, floor) if s["error_q25"] != FAILED else y
    hi = s["error_q75"]
    hi = FAIL_Y if hi in (None, FAILED) else max(hi, floor)
    if name != "physics":
        ax.errorbar([x], [y], yerr=[[y - min(lo, y)], [max(hi - y, 0)]], fmt="none",
                    ecolor=sty["color"], alpha=0.5, lw=1, zorder=2)
        if s["speedup_min"] and s["speedup_max"]:
            ax.plot([s["speedup_min"], s["speedup_max"]], [y, y], "-", color=sty["color"],
                    alpha=0.35, lw=1, zorder=2)
    ax.scatter([x], [y], marker=sty["marker"], s=70, color=sty["color"], edgecolor="black",
               linewidth=0.6, zorder=5)
    label = (f"{no}  {name}: error 0 (drawn at {floor:g})" if name == "physics"
             else f"{no}  {name}: {s['error_median']:.2g} at {x:.2g}x")
    if s["n_failed_at"]:
        label += f", {s['n_failed_at']}/{s['n_error']} failed"
    return label


def _summaries(ev: Evaluation, tag: str, at: int, output: bool) -> tuple[dict, float]:
    """The methods' summaries on a dataset and the error axis' floor."""
    pts, errs_pos = {}, []
    for name in ev.method_names:
        s = evaldata.summary(ev, name, tag, at, output)
        if s["n"] == 0:
            continue
        pts[name] = s
        if s["error_median"] not in (None, FAILED) and s["error_median"] > 0:
            errs_pos.append(s["error_median"])
    floor = 10 ** math.floor(math.log10(min(errs_pos) / 3)) if errs_pos else 1e-6
    return pts, min(floor, 1e-3)


def _accuracy_panel(ax, ev: Evaluation, tag: str, pts: dict, floor: float, front: list,
                    st: dict, nums: dict) -> list[tuple[float, float, str]]:
    """The log-log panel of one dataset; returns the (x, y, number) of its points."""
    y_of = _y_of(floor)
    for chain in _chains(ev):
        ok = [(pts[n]["speedup_median"], y_of(pts[n])) for n in chain
              if n in pts and pts[n]["speedup_median"]]
        if len(ok) > 1:
            ax.plot(*zip(*ok, strict=True), "-", color=st[chain[-1]]["color"], lw=1.2,
                    alpha=0.7, zorder=1)
    if front:
        ax.plot([pts[n]["speedup_median"] for n in front], [y_of(pts[n]) for n in front],
                "-", color="green", lw=7, alpha=0.2, zorder=0, solid_capstyle="round",
                label=textwrap.fill("Pareto front: " + ", ".join(front), 60))
    order = sorted((s["speedup_median"] or 0, n) for n, s in pts.items())
    failed_rank = {n: k for k, n in enumerate(n for _, n in order if y_of(pts[n]) >= FAIL_Y)}
    out = []
    for name in sorted(pts, key=nums.get):
        s, x = pts[name], pts[name]["speedup_median"]
        if not x:
            continue
        y = y_of(s)
        if y >= FAIL_Y:  # stagger failures upwards
            y = FAIL_Y * 1.45 ** failed_rank[name]
        label = _method_point(ax, name, s, x, y, floor, st[name], nums[name])
        ax.scatter([], [], marker="X" if y >= FAIL_Y else st[name]["marker"],
                   color=st[name]["color"], edgecolor="black", linewidth=0.6, label=label)
        out.append((x, y, str(nums[name])))
    ax.axhline(RMSE_LIMIT, color="red", lw=0.8, ls="--")
    ax.text(0.02, RMSE_LIMIT * 1.08, f"failure bound (rel_rmse {RMSE_LIMIT}); failed "
            "methods drawn above it", transform=ax.get_yaxis_transform(), fontsize=7,
            color="red")
    ax.axvline(1.0, color="grey", lw=0.6, ls=":")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylim(floor / 2, FAIL_Y * 1.45 ** max(len(failed_rank), 1) * 1.3)
    xs = [p[0] for p in out]
    if xs:
        ax.set_xlim(min(xs) / 2, max(xs) * 2)
    _speed_ticks(ax)
    return out


def speed_accuracy(ev: Evaluation, path: Path, at: int = 1000) -> dict:
    """Speedup over the reference (x, log) against rel_rmse at step `at` (y, log); below,
    the front's corner on a linear error axis. Points carry their method's number (the
    legend lists them), placed so that no two labels overlap."""
    at = min(at, ev.settings["steps"])
    output = evaldata.has_field(ev, "speedup_output")
    st, nums, tags = style(ev), numbers(ev), ev.datasets
    fig, axes = plt.subplots(2, len(tags), figsize=(7.0 * len(tags), 14.0), squeeze=False,
                             gridspec_kw={"height_ratios": [1.45, 1.0]})
    panels, fronts = [], {}
    for ax, zax, tag in zip(axes[0], axes[1], tags, strict=True):
        pts, floor = _summaries(ev, tag, at, output)
        fronts[tag] = front = evaldata.front_of(ev, tag, at, output)
        panels.append((ax, _accuracy_panel(ax, ev, tag, pts, floor, front, st, nums)))
        ax.set_xlabel(textwrap.fill(speed_label(ev, output), 70))
        ax.set_ylabel(f"rel_rmse at step {at} (median over scenes; bars: quartiles)")
        ax.set_title(_dataset_title(ev, tag), fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2,
                  frameon=False, title="number: method", title_fontsize=7)
        panels.append((zax, _front_zoom(zax, pts, front, st, at, nums)))
    fig.suptitle(f"Speed against accuracy at step {at}\nlines: the reference and its "
                 "larger-dt / coarse-grid baselines; green: the Pareto front", fontsize=11)
    fig.tight_layout()
    boxes = []
    for ax, pp in panels:  # labels last: the layout is final
        arts = place_labels(ax, [(x, y) for x, y, _ in pp], [t for _, _, t in pp],
                            fontsize=8)
        r = fig.canvas.get_renderer()
        boxes.append([tuple(Text.get_window_extent(a, r).extents) for a in arts])
    _save(fig, path)
    return {"points": sum(len(pp) for ax, pp in panels[::2]), "front": fronts,
            "label_boxes": boxes, "output_rate": output}


def _front_zoom(ax, pts: dict, front: list[str], st: dict, at: int, nums: dict) -> list:
    """The region of the Pareto front on a linear error axis: every method that did not fail
    with a median error up to ZOOM x the front's largest: the crowded corner of the log plot.
    Returns the (x, y, number) of its points."""
    errs = [pts[n]["error_median"] for n in front if pts[n]["error_median"]]
    if not errs:
        ax.text(0.5, 0.5, "the front is the reference alone: nothing to zoom on",
                ha="center", va="center", transform=ax.transAxes, fontsize=9)
        ax.set_axis_off()
        return []
    top = ZOOM * max(errs)
    shown = sorted((nums[n], n) for n, s in pts.items()
                   if s["speedup_median"] and s["error_median"] not in (None, FAILED)
                   and 0 < s["error_median"] <= top)
    fx = [pts[n]["speedup_median"] for n in front if pts[n]["error_median"]]
    fy = [100 * pts[n]["error_median"] for n in front if pts[n]["error_median"]]
    ax.plot(fx, fy, "-", color="green", lw=7, alpha=0.2, zorder=0, solid_capstyle="round")
    out = []
    for no, name in shown:
        x, y = pts[name]["speedup_median"], 100 * pts[name]["error_median"]
        ax.scatter([x], [y], marker=st[name]["marker"], s=70, color=st[name]["color"],
                   edgecolor="black", linewidth=0.6, zorder=5,
                   label=f"{no}  {name} ({y:.2f}%, {x:.3g}x)")
        out.append((x, y, str(no)))
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2,
              frameon=False, title="number: method (median error, speedup)",
              title_fontsize=7)
    ax.set_xscale("log")
    xs = [x for x, _, _ in out]
    ax.set_xlim(min(xs) / 1.5, max(xs) * 3.0)
    _speed_ticks(ax)
    ys = [y for _, y, _ in out]
    ax.set_ylim(0, max(ys) * 1.15)
    ax.set_xlabel("speedup over the reference solver (median over scenes)")
    ax.set_ylabel(f"rel_rmse at step {at}, % (median over scenes)")
    ax.set_title(f"zoom on the front: every method up to {100 * top:.2g}% ({ZOOM:g}x the "
                 "front's largest error); green: the front", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    return out


# ---------------------------------------------------------------------------- 2
def _curve(ev: Evaluation, name: str, tag: str) -> tuple[list, list, list, list, list]:
    """(steps, median, lo, hi, failures [(step, scene)]) over the dataset's scenes."""
    pairs = ev.entries(name, tag)
    steps = evaldata.curve_steps(ev)
    med, lo, hi, xs = [], [], [], []
    fails = []
    for _, e in pairs:
        s, _, reason = evaldata.stable_of(e)
        if reason is not None:
            fails.append(max(s, 1))
    for c in steps:
        vals = [evaldata.error_at(e, c) for _, e in pairs]
        vals = [v for v in vals if v is not None]
        if not vals:
            continue
        finite = [v for v in vals if v != FAILED and v > 0]
        m = evaldata.median(vals)
        if not finite:
            continue
        xs.append(c)
        med.append(m if m != FAILED else math.nan)
        lo.append(min(finite))
        hi.append(max(finite))
    return xs, med, lo, hi, fails


#: at most this many series share an error-against-step panel (each its own colour)
PER_PANEL = 8
PANEL_COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b",
                 "#e377c2", "#17becf"]
PANEL_STYLES = ["-", "--", "-", "--", "-", "--", "-", "--"]


def step_groups(ev: Evaluation, reference: bool = False) -> list[tuple[str, list[str]]]:
    """Learned models, then the physics baselines (the reference among them if
    `reference`), in groups of at most PER_PANEL series: (title, methods) per group."""
    learned = [n for n in ev.method_names if ev.methods[n]["kind"] != "physics"]
    physics = [n for n in ev.method_names if ev.methods[n]["kind"] == "physics"
               and (reference or n != "physics")]
    out = []
    for title, names in (("learned models", learned),
                         ("physics baselines" if reference else
                          "physics baselines (the reference has error 0: not drawn)",
                          physics)):
        parts = math.ceil(len(names) / PER_PANEL)
        for k in range(parts):
            size = math.ceil(len(names) / parts)
            chunk = names[k * size:(k + 1) * size]
            out.append((title + (f", {k + 1} of {parts}" if parts > 1 else ""), chunk))
    return out


def _step_series(ax, ev: Evaluation, tag: str, names: list[str]) -> int:
    """One panel's series, each its own colour; returns how many curves it drew."""
    curves = 0
    for k, n in enumerate(names):
        xs, med, lo, hi, fails = _curve(ev, n, tag)
        c, ls = PANEL_COLOURS[k % len(PANEL_COLOURS)], PANEL_STYLES[k % len(PANEL_STYLES)]
        if xs:
            ax.fill_between(xs, lo, hi, color=c, alpha=0.08, lw=0)
            ax.plot(xs, med, ls, color=c, lw=1.7, label=n)
            curves += 1
        else:
            ax.plot([], [], ls, color=c, lw=1.7, label=f"{n} (no stable step)")
        if fails:
            ax.scatter(fails, [RMSE_LIMIT] * len(fails), marker="x", color=c, s=28,
                       zorder=4)
    return curves


def error_vs_step(ev: Evaluation, path: Path) -> dict:
    """rel_rmse against step, log-log: median (line) and range (band) over scenes, learned
    models above, physics baselines below (at most PER_PANEL series a row, each its own
    colour), one column per dataset; X = a scene's failure."""
    groups = step_groups(ev) or [("the reference alone (error 0: nothing to draw)", [])]
    tags = ev.datasets
    fig, axes = plt.subplots(len(groups), len(tags), figsize=(6.4 * len(tags) + 2.2,
                                                               4.3 * len(groups)),
                             squeeze=False, sharex=True)
    curves = 0
    top = max([ev.settings["steps"]] + [ev.settings.get("long") or 0])
    for gi, (gname, names) in enumerate(groups):
        for ti, tag in enumerate(tags):
            ax = axes[gi][ti]
            curves += _step_series(ax, ev, tag, names)
            ax.axhline(RMSE_LIMIT, color="red", lw=0.8, ls="--")
            if ev.settings.get("long"):
                ax.axvline(ev.settings["steps"], color="grey", lw=0.7, ls=":")
                few = ev.settings.get("long_scenes")  # None: every scene ran long
                label = ("long runs:\nfewer scenes" if few and few < len(ev.scenes_of(tag))
                         else "long runs")
                ax.text(ev.settings["steps"] * 1.15, 0.03, label,
                        fontsize=7, color="grey", transform=ax.get_xaxis_transform())
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlim(1, top * 1.2)
            ax.set_xlabel("step (dt = 1 ms of simulated time each)")
            ax.set_ylabel("rel_rmse (median line, min-max band)")
            ax.set_title(f"{_dataset_title(ev, tag)} - {gname}", fontsize=9)
            ax.grid(True, which="major", alpha=0.3)
        ax.scatter([], [], marker="x", color="black", label="a scene's failure")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    fig.suptitle("Error against step: median and range over scenes\neach X: a scene leaving "
                 "the stability bounds at that step (red dashes: the bound)", fontsize=11)
    fig.tight_layout()
    _save(fig, path)
    return {"curves": curves, "panels": [names for _, names in groups]}


# ---------------------------------------------------------------------------- 3
def _vertex_ticks(ax, lo: float, hi: float) -> None:
    """Readable ticks on a log x axis (vertex counts, weights): decades over two decades or
    more, 1-2-5 values inside a narrower range, finer steps or three log-spaced values when
    it spans less than that; the
    minor labels (which overprint on a range under a decade) are dropped."""
    ticks: list[float] = []
    wide = lo > 0 and hi / lo >= 100  # two decades or more: decades only, or labels collide
    for steps in (((1,),) if wide else ((1, 2, 5), (1, 1.5, 2, 3, 5, 7))):
        ticks = [m * 10 ** e for e in range(0, 10) for m in steps if lo <= m * 10 ** e <= hi]
        if len(ticks) >= 2:
            break
    if len(ticks) < 2 and 0 < lo < hi:
        ticks = [float(f"{t:.2g}") for t in np.geomspace(lo, hi, 5)[1:-1]]
    if len(ticks) >= 2:
        ax.set_xticks(ticks)
        ax.set_xticklabels([f"{t:g}" for t in ticks])
    ax.xaxis.set_minor_formatter(NullFormatter())
