"""The report's reading of the newer per-record fields, and its small-sample rule.

Records written since the output-rate judge carry `fps`, `rel_rmse_max_at`, `mm`,
`cost_output` / `speedup_output`, `spread_at`, `error_over_spread_at` and a scene's
`predictability_horizon`; older ones lack them. A column appears only when some record of
the evaluation has its field, so a report of older records reads as it did.

Small samples: a median, quartile or Pareto front over fewer than `MIN_SCENES` scenes is an
anecdote; `small_sample_warning` says so, naming the count, for the top of the README.
"""

from __future__ import annotations

import math

from swatch.rollout import evaldata
from swatch.rollout.evaldata import FAILED, MM_KEYS, Evaluation

#: fewer scenes than this in a dataset: its statistics are flagged at the top of the report
MIN_SCENES = 8
MM_HEADERS = {"at_1": "mm @1", "at_50": "mm @50", "at_1s": "mm @1 s", "rollout": "mm rollout RMS",
              "max_vertex": "mm worst vertex"}


def pct(v) -> str:
    if v is None:
        return "-"
    if v == FAILED:
        return "failed"
    if v == 0:
        return "0"
    return f"{100 * v:.2g}%"


def num(v, fmt: str = ".3g") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else \
        format(v, fmt)


def _median(vals) -> float | None:
    return evaldata.median([v for v in vals if v is not None])


def _cell(vals: list, fmt) -> str:
    """The median of the values present, with how many when some are missing (null: the
    rollout stopped first), e.g. `32 (3 of 16)`."""
    have = [v for v in vals if v is not None]
    text = fmt(_median(have))
    return text if len(have) == len(vals) or not have else f"{text} ({len(have)} of {len(vals)})"


def output_columns(ev: Evaluation, at: int) -> list[tuple[str, object]]:
    """(header, cell function (method, dataset) -> text) of the newer fields present."""
    def col(read, fmt=num):
        return lambda n, t: _cell([read(e) for _, e in ev.entries(n, t)], fmt)

    cols = []
    if evaldata.has_field(ev, "rel_rmse_max_at"):
        cols.append((f"max rel_rmse over frames to {at} (median)",
                     col(lambda e: evaldata.max_error_at(e, at), pct)))
    if evaldata.has_field(ev, "mm"):
        cols += [(MM_HEADERS[k] + " (median)", col(lambda e, k=k: evaldata.mm_of(e, k)))
                 for k in MM_KEYS]
    if evaldata.has_field(ev, "cost_output"):
        cols.append(("cost at output rate CPU s/s (median) [speedup]",
                     lambda n, t: _cost_cell(ev, n, t)))
    if evaldata.has_field(ev, "error_over_spread_at"):
        cols.append((f"rel_rmse / spread @{at} (median)",
                     col(lambda e: evaldata.at_step(e, "error_over_spread_at", at))))
    if evaldata.has_field(ev, "bar_at"):
        cols.append((_bar_header(ev, at), lambda n, t: _bar_cell(ev, n, t, at)))
    return cols


def _bar_header(ev: Evaluation, at: int) -> str:
    """The per-scene bar's column header, with the bar's settings as recorded."""
    bars = {(b.get("tolerance"), b.get("spread_factor")) for r in ev.doc["results"]
            if isinstance(b := r.get("bar"), dict)}
    if len(bars) == 1:
        tol, c = next(iter(bars))
        return (f"meets the bar @{at}: rel_rmse <= max({100 * tol:g}%, {c:g} s), "
                "plausible past the horizon (scenes)")
    return f"meets the physics-spread bar @{at} (scenes)"


def _bar_cell(ev: Evaluation, name: str, tag: str, at: int) -> str:
    """`k/n`: the scenes whose record meets the bar at `at` (docs/uncertainty.md); a scene
    whose run stopped before `at` does not."""
    pairs = ev.entries(name, tag)
    marks = [(e.get("bar_at") or {}).get(str(at)) for _, e in pairs]
    if all(m is None for m in marks):
        return "-"
    return f"{sum(m is True for m in marks)}/{len(marks)}"


def _cost_cell(ev: Evaluation, name: str, tag: str) -> str:
    pairs = ev.entries(name, tag)
    c = _median(evaldata.cost_output_of(e) for _, e in pairs)
    s = _median(evaldata.speedup_output_of(e) for _, e in pairs)
    return f"{num(c)} [{num(s)}x]" if c is not None else "-"


def small_sample_warning(ev: Evaluation) -> list[str]:
    """README lines (empty when every dataset has MIN_SCENES scenes or more)."""
    few = [(t, len(ev.scenes_of(t))) for t in ev.datasets if len(ev.scenes_of(t)) < MIN_SCENES]
    if not few:
        return []
    where = ", ".join(f"{n} scene{'s' if n != 1 else ''} in `{t}`" for t, n in few)
    return [f"> **Small sample: {where}.** The medians, quartiles and Pareto fronts below "
            f"rest on fewer than {MIN_SCENES} scenes: read them as examples, not as what "
            "to expect of a method.", ""]


def run_lines(ev: Evaluation) -> list[str]:
    """What the newer fields say about the run: the output rate, the ensemble's horizon."""
    out = []
    fps = sorted({f for r in ev.doc["results"] if (f := evaldata.fps_of(r)) is not None})
    if fps:
        rate = ", ".join("every step" if f == 0 else f"{f:g} fps" for f in fps)
        out.append(f"Methods are judged at the output rate ({rate}): errors at each output "
                   "frame, the largest over the frames up to a step, costs charged per "
                   "delivered frame (a reduced model's decodes included).")
    for tag in ev.datasets:
        keys = ev.scenes_of(tag)
        hs = [h for k in keys if (h := evaldata.predictability_horizon(ev, k)) is not None]
        if hs:
            out.append(f"`{tag}`: the physics ensemble's predictability horizon is recorded "
                       f"on {len(hs)} of {len(keys)} scenes: median {num(_median(hs), '.0f')} "
                       f"steps (fewest {min(hs)}, most {max(hs)}); past it, pointwise error "
                       "says less than plausibility.")
    return out
