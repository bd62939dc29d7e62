"""The report's intervals: every median with its 95% bootstrap interval over scenes, and
every learned model compared scene by scene with every physics baseline
(`swatch.rollout.confidence`), so the text claims only what the intervals support."""

from __future__ import annotations

import math

from swatch.rollout import confidence, evaldata
from swatch.rollout.evaldata import FAILED, Evaluation


def _pct(v: float) -> str:
    if v is None:
        return "-"
    if math.isinf(v):
        return "failed"
    return "0" if v == 0 else f"{100 * v:.2g}%"


def _x(v: float) -> str:
    if v is None:
        return "-"
    if math.isinf(v):
        return "inf"
    return f"{v:.3g}"


def _count(k: float) -> str:
    return "-" if math.isinf(k) else f"{int(k):,}"


def per_scene(ev: Evaluation, method: str, tag: str, at: int, output: bool
              ) -> dict[tuple[str, int], tuple[float, float | None]]:
    """scene key -> (error at `at`, inf for a failure; cost) for the scenes the method ran to
    `at` (or failed before)."""
    out = {}
    for sc, e in ev.entries(method, tag):
        err = evaldata.error_at(e, at)
        if err is None:
            continue
        cost = (evaldata.cost_output_of(e) or evaldata.cost_of(e)) if output \
            else evaldata.cost_of(e)
        out[(sc["dataset"], int(sc["index"]))] = (math.inf if err == FAILED else err, cost)
    return out


def compare(ev: Evaluation, method: str, base: str, tag: str, at: int, output: bool
            ) -> confidence.Paired | None:
    a, b = per_scene(ev, method, tag, at, output), per_scene(ev, base, tag, at, output)
    keys = sorted(set(a) & set(b))
    return confidence.paired([a[k][0] for k in keys], [b[k][0] for k in keys],
                             [a[k][1] for k in keys], [b[k][1] for k in keys])


def _baselines(ev: Evaluation) -> list[str]:
    """The physics methods a learned model is compared with (the reference is exact: every
    method is less accurate than it, so it is left out)."""
    return [n for n in ev.method_names if ev.methods[n]["kind"] == "physics"
            and n != "physics"]


def front_claims(ev: Evaluation, tag: str, front: list[str], at: int, output: bool) -> str:
    """Per learned model on the front, what the paired comparison with each physics method on
    the front supports (the medians alone put it there)."""
    learned = [n for n in front if ev.methods[n]["kind"] != "physics"]
    phys = [n for n in front if ev.methods[n]["kind"] == "physics" and n != "physics"]
    parts = []
    for m in learned:
        said = [confidence.verdict(compare(ev, m, b, tag, at, output), b) for b in phys]
        if said:
            parts.append(f"`{m}`, scene by scene: " + "; ".join(said))
    return ("; ".join(parts) + ".") if parts else ""


def interval_lines(ev: Evaluation, tag: str, at: int, output: bool) -> list[str]:
    """Two tables: medians with intervals per method; learned models against each physics
    baseline, scene by scene."""
    lines = [f"Medians over the scenes of `{tag}` with 95% bootstrap intervals "
             f"({confidence.N_BOOT} resamples over scenes; a failure counts as an error above "
             "every other), and how many scenes a draw would need for the error median's "
             "interval to be at most +-0.1 points of rel_rmse, or +-10% of the median (this "
             "draw's half-width scaled as 1 / sqrt(scenes); - where the interval reaches a "
             "failure):", "",
             f"| method | scenes | rel_rmse @{at} median [95%] | speedup median [95%] | "
             "scenes for +-0.1 pt | for +-10% |",
             "|---|---|---|---|---|---|"]
    for n in ev.method_names:
        ps = per_scene(ev, n, tag, at, output)
        if not ps:
            continue
        e = confidence.median_ci([v[0] for v in ps.values()])
        sp = [evaldata.speedup_output_of(x) or evaldata.speedup_of(x) if output
              else evaldata.speedup_of(x) for _, x in ev.entries(n, tag)]
        s = confidence.median_ci([v for v in sp if v is not None]) if any(
            v is not None for v in sp) else None
        sp_txt = f"{_x(s[0])}x [{_x(s[1])} - {_x(s[2])}]" if s else "-"
        need = [confidence.scenes_for(e, len(ps), w, rel) for w, rel in ((1e-3, False),
                                                                          (0.1, True))]
        lines.append(f"| `{n}` | {len(ps)} | {_pct(e[0])} [{_pct(e[1])} - {_pct(e[2])}] | "
                     f"{sp_txt} | " + " | ".join(_count(k) for k in need) + " |")
    learned = [n for n in ev.method_names if ev.methods[n]["kind"] != "physics"]
    rows = []
    for m in learned:
        for b in _baselines(ev):
            p = compare(ev, m, b, tag, at, output)
            if p is None:
                continue
            br, er, cr = p.better, p.error_ratio, p.cost_ratio
            rows.append(f"| `{m}` | `{b}` | {p.n} | {100 * br[0]:.0f}% [{100 * br[1]:.0f} - "
                        f"{100 * br[2]:.0f}%] | {_x(er[0])} [{_x(er[1])} - {_x(er[2])}] | "
                        + (f"{_x(cr[0])} [{_x(cr[1])} - {_x(cr[2])}]" if cr else "-")
                        + f" | {confidence.verdict(p, b).split(' (')[0]} |")
    if rows:
        lines += ["", "Each learned model against each physics baseline on the same scenes: "
                  "the share of scenes where it is more accurate (ties count half), the median "
                  "of the per-scene error ratios and cost ratios (model / baseline), each with "
                  "its 95% interval; the verdict needs the share's whole interval on one side "
                  "of one half.", "",
                  "| model | baseline | scenes | more accurate on | error ratio [95%] | "
                  "cost ratio [95%] | verdict |", "|---|---|---|---|---|---|---|", *rows]
    return lines
