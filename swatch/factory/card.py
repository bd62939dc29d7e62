"""Dataset cards: one Markdown page per dataset config, generated from the config itself.

A card says what a dataset is for (the config file's leading comment, verbatim minus its
command lines), what each scene draws and from what range, what is fixed, how large the
cloths, the time grid, the material, the colliders and the shards are, and how to make it.
Everything but the comment comes from the parsed `DatasetConfig` (so defaults count) and from
the scenes the sampler draws (cheap: no solver), so a card cannot drift from its config:
`tests/test_cards.py` compares every card under docs/datasets/ with `card()` now.
"""

from __future__ import annotations

import re
import tomllib
from collections import Counter
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from swatch.core.errors import human_bytes
from swatch.factory import resources
from swatch.factory.config import (
    FORMAT_VERSION,
    SECTIONS,
    TOP_KEYS,
    Choice,
    ConfigError,
    DatasetConfig,
    Range,
    load_config,
)
from swatch.factory.material import worst_substeps
from swatch.factory.sampler import sample_scene
from swatch.factory.scene import Scene

#: dotted key -> (unit, what it is), as config.py's comments and docs/data.md state them; a
#: key missing here fails tests/test_cards.py, so a new config key cannot go undescribed
KEYS: dict[str, tuple[str, str]] = {
    "split.train": ("fraction", "share of scenes in the training split (by a hash of the index)"),
    "split.val": ("fraction", "share of scenes in the validation split"),
    "split.test": ("fraction", "share of scenes in the test split"),
    "grid.rows": ("vertices", "rows of the vertex grid"),
    "grid.cols": ("vertices", "columns of the vertex grid"),
    "grid.spacing": ("m", "rest spacing h between grid neighbours"),
    "material.density": ("kg/m^2", "areal density; vertex mass = density * spacing^2"),
    "material.weight_strain": ("1", "target strain of the top springs under the cloth's own "
                               "weight (k_struct derives from it)"),
    "material.shear_ratio": ("1", "k_shear / k_struct"),
    "material.bend_ratio": ("1", "k_bend / k_struct"),
    "material.spring_damping": ("fraction", "of the largest stable spring damping at the "
                                "scene's substep"),
    "material.damping": ("1/s", "global velocity damping c of a = a_pre - c v"),
    "material.strain_limit": ("1", "Provot strain limit tau (0 = off), a safety net"),
    "material.strain_iterations": ("sweeps", "the strain limit's sweep cap"),
    "material.strain_tolerance": ("1", "the strain limit's relative convergence tolerance"),
    "material.friction": ("1", "Coulomb friction coefficient of contacts (ground, sphere)"),
    "material.max_stretch": ("x rest length", "a scene stretching a spring past it is rejected"),
    "material.stability_margin": ("fraction", "of the stable substep the stiffness and global "
                                  "damping may use"),
    "material.k_struct": ("N/m", "structural stiffness, as given"),
    "material.k_shear": ("N/m", "shear stiffness, as given"),
    "material.k_bend": ("N/m", "bending stiffness, as given"),
    "material.mass": ("kg", "mass per vertex, as given"),
    "pin.modes": ("", "pin pattern"),
    "pin.handle_amplitude": ("fraction", "handle amplitude, of the cloth's larger side"),
    "pin.handle_frequency": ("Hz", "handle frequency"),
    "wind.modes": ("", "wind mode"),
    "wind.speed": ("m/s", "wind speed (direction: azimuth uniform on the circle)"),
    "wind.elevation": ("rad", "elevation of the wind above the horizontal"),
    "wind.drag": ("kg/(m^2 s)", "drag per unit cloth area; vertex drag = drag * spacing^2"),
    "wind.gust_amplitude": ("fraction", "gust modulation of the wind velocity"),
    "wind.gust_frequency": ("Hz", "gust frequency"),
    "orientation.modes": ("", "initial orientation of the cloth"),
    "orientation.tilt": ("rad", "tilt of a tilted cloth"),
    "orientation.perturbation": ("fraction", "initial noise, of the spacing"),
    "sphere.probability": ("", "a sphere collider in the scene"),
    "sphere.radius": ("fraction", "sphere radius, of the cloth's smaller side"),
    "sphere.overlap": ("fraction", "how far the sphere reaches through the cloth, of its radius"),
    "sphere.offset": ("fraction", "sideways offset of the centre, of the cloth width"),
    "sphere.depth": ("fraction", "centre below the top edge, of the hanging length"),
    "ground.probability": ("", "a ground plane under a pinned cloth (pin none always has one)"),
    "ground.height": ("fraction", "ground below the top edge, of the hanging length"),
    "ground.drop": ("fraction", "fall height of an unpinned cloth, of its larger side"),
    "time.dt": ("s", "time step: the grid of steps and saved frames"),
    "time.n_steps": ("steps", "steps simulated per scene"),
    "time.save_every": ("steps", "a frame is saved every this many steps"),
    "time.max_substeps": ("per dt", "a config whose stiffest scene needs more is refused"),
    "time.substeps": ("", "rule: stable (fewest stable) or auto (doubled to convergence.target)"),
    "convergence.check": ("", "record each truth against itself at twice the substeps"),
    "convergence.target": ("rel_rmse", "the bar for auto substeps and scenes_over_target"),
    "convergence.max_doublings": ("", "auto substeps double at most this often"),
    "collision.self": ("", "self-collision in every scene (docs/physics.md)"),
    "collision.thickness": ("x spacing", "the distance layers are kept apart"),
    "collision.friction": ("1", "Coulomb friction coefficient between layers"),
    "design.kind": ("", "sampling design: random draws, a Latin hypercube, or the box's "
                    "corners (docs/data.md, Sampling designs)"),
    "design.params": ("slots", "the parameters the design places (lhs: all drawn if empty)"),
    "design.midpoints": ("", "corners: the edge midpoints too"),
    "design.corners_every": ("scenes", "random or lhs: every k-th scene on a corner of the "
                             "named ranges, the corners in turn (0: off)"),
}

#: a comment line (or its tail) that is a shell command, not prose
_COMMAND_START = ("mpiexec ", "srun ", "sbatch ", "swatch ", "python ")
_INLINE_COMMAND = re.compile(r"\s(?=(?:mpiexec|srun|sbatch) )")


class NotADatasetConfig(ConfigError):
    """A TOML file that is not a dataset config (a pipeline or experiment file); one line
    naming the file, and `reason` without it (for the index)."""

    def __init__(self, path: str | Path, reason: str) -> None:
        super().__init__(f"{path}: not a dataset config ({reason})")
        self.reason = reason


# ---------------------------------------------------------------------------- loading
def load_dataset_config(path: str | Path) -> DatasetConfig:
    """The dataset config at `path`, or NotADatasetConfig naming the file when the TOML is
    some other kind of file (a bad dataset config keeps its own keyed message)."""
    try:
        return load_config(path)
    except ConfigError as exc:
        try:
            d = tomllib.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            raise exc from None
        foreign = sorted(set(d) - TOP_KEYS - set(SECTIONS))
        if foreign and "name" not in d and "n_scenes" not in d:
            gen = d.get("generate")
            hint = (f"; its dataset config is {gen['config']}"
                    if isinstance(gen, dict) and isinstance(gen.get("config"), str) else "")
            tables = ", ".join(f"[{k}]" for k in foreign)
            raise NotADatasetConfig(path, f"no name or n_scenes; {tables} are not dataset "
                                          f"sections{hint}") from None
        raise


def shown_path(path: str | Path) -> str:
    """The path as a card prints it: relative to the working directory when under it, so a
    card made from the repository root reads the same on every machine."""
    p = Path(path)
    try:
        return p.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return p.as_posix()


# ---------------------------------------------------------------------------- the comment
def leading_comment(text: str) -> list[str]:
    """The config file's leading comment block, one entry per line, without the `# `."""
    out = []
    for line in text.lstrip("\n").splitlines():
        if not line.startswith("#"):
            break
        out.append(line[2:] if line.startswith("# ") else line[1:])
    return out


def split_commands(lines: list[str]) -> tuple[list[str], list[str]]:
    """(prose, commands): a line that starts with a command, a command at the end of a line
    and the backslash-continued lines after one are commands; the rest is kept verbatim."""
    prose: list[str] = []
    commands: list[str] = []
    cont = False
    for line in lines:
        if cont:
            commands.append("    " + line.strip())
        elif line.strip().startswith(_COMMAND_START):
            commands.append(line.strip())
        else:
            head, *tail = _INLINE_COMMAND.split(line, maxsplit=1)
            prose.append(head.rstrip() if tail else line)
            commands += [t.strip() for t in tail]
            if not tail:
                continue
        cont = commands[-1].endswith("\\")
    return prose, commands


def purpose_lines(path: str | Path) -> tuple[list[str], list[str]]:
    """(what it is for, the commands it names) from the config file's leading comment."""
    prose, commands = split_commands(leading_comment(Path(path).read_text()))
    while prose and not prose[-1].strip():
        prose.pop()
    return prose, commands


def first_sentence(prose: list[str], name: str, limit: int = 200) -> str:
    """The purpose in one sentence (for the index): up to the first full stop outside
    parentheses that ends a sentence, without a leading `name:`; past `limit` characters,
    cut at the last clause (`; `) or comma before it."""
    text = _sentence(prose, name)
    if len(text) <= limit:
        return text
    cut = max(text.rfind("; ", 0, limit), text.rfind(", ", 0, limit))
    return text[:cut if cut > 0 else limit] + " ..."


def _sentence(prose: list[str], name: str) -> str:
    text = " ".join(t.strip() for t in prose).strip()
    if text.lower().startswith(f"{name.lower()}:"):
        text = text[len(name) + 1:].strip()
    depth = 0
    for i, ch in enumerate(text):
        depth += (ch == "(") - (ch == ")")
        if ch == "." and depth == 0 and (i + 1 == len(text) or text[i + 1] == " "):
            return text[:i + 1]
    return text


# ---------------------------------------------------------------------------- values
def num(x: float) -> str:
    return f"{x:g}"


def sig3(x: float) -> str:
    return f"{x:.3g}"


def options(choice: Choice) -> list[tuple[str, float]]:
    """The options a choice can draw (weight > 0) with their probabilities."""
    live = [(n, w) for n, w in choice.options if w > 0]
    total = sum(w for _, w in live)
    return [(n, w / total) for n, w in live]


def _choice_text(choice: Choice) -> str:
    live = [(n, w) for n, w in choice.options if w > 0]
    if len({w for _, w in live}) == 1:
        return ", ".join(f"`{n}`" for n, _ in live) + (" (equal odds)" if len(live) > 1 else "")
    total = sum(w for _, w in live)
    return ", ".join(f"`{n}` {num(w)} ({100 * w / total:.0f}%)" for n, w in live)


def value_text(v: Any) -> str:
    """A config value as a card shows it: `[lo, hi]`, a choice with its weights, or the value."""
    if isinstance(v, Range):
        return num(v.lo) if v.lo == v.hi else f"[{num(v.lo)}, {num(v.hi)}]"
    if isinstance(v, Choice):
        return _choice_text(v)
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, str):
        return f'"{v}"'
    return num(v) if isinstance(v, float) else str(v)


def is_drawn(key: str, v: Any) -> bool:
    """Whether scenes differ in this key: a real range, a choice of two or more, or a
    collider's probability strictly between 0 and 1."""
    if isinstance(v, Range):
        return v.lo < v.hi
    if isinstance(v, Choice):
        return len(options(v)) > 1
    return key.endswith(".probability") and 0.0 < v < 1.0


def entries(cfg: DatasetConfig) -> list[tuple[str, Any]]:
    """(dotted key, value) of every section key the config uses (unset explicit ones out)."""
    out = []
    for sec in SECTIONS:  # the split is the summary's, not a scene parameter
        if sec == "split":
            continue
        obj = getattr(cfg, sec)
        out += [(f"{sec}.{f.name}", getattr(obj, f.name)) for f in fields(obj)
                if getattr(obj, f.name) is not None]
    return out


def unused(cfg: DatasetConfig) -> dict[str, str]:
    """Keys no scene of this config reads (or that change nothing), and why."""
    pins = {n for n, _ in options(cfg.pin.modes)}
    winds = {n for n, _ in options(cfg.wind.modes)}
    pinned = bool(pins - {"none"})
    ground = "none" in pins or (pinned and cfg.ground.probability > 0)
    why: dict[str, str] = {}

    def mark(reason: str, *keys: str) -> None:
        why.update(dict.fromkeys(keys, reason))

    if "handle" not in pins:
        mark("no handle pin", "pin.handle_amplitude", "pin.handle_frequency")
    if winds <= {"off"}:
        mark("no wind", "wind.speed", "wind.elevation", "wind.drag")
    if "gusty" not in winds:
        mark("no gusty wind", "wind.gust_amplitude", "wind.gust_frequency")
    if "tilted" not in {n for n, _ in options(cfg.orientation.modes)}:
        mark("no tilted cloth", "orientation.tilt")
    if cfg.sphere.probability == 0:
        mark("no sphere", "sphere.radius", "sphere.overlap", "sphere.offset", "sphere.depth")
    elif not pinned:
        mark("no pinned cloth", "sphere.depth")
    if not pinned:
        mark("no pinned cloth", "ground.probability")
    if not (pinned and cfg.ground.probability > 0):
        mark("no ground under a pinned cloth", "ground.height")
    if "none" not in pins:
        mark("no unpinned cloth", "ground.drop")
    if cfg.sphere.probability == 0 and not ground:
        mark("no collider to touch", "material.friction")
    if cfg.material.strain_limit == 0:
        mark("strain limit off", "material.strain_iterations", "material.strain_tolerance")
    if cfg.time.substeps != "auto":
        mark('time.substeps is "stable"', "convergence.max_doublings")
    return why


# ---------------------------------------------------------------------------- tables
def md_row(*cells: str) -> str:
    return "| " + " | ".join(cells) + " |"


def _key_table(rows: list[tuple[str, Any]], head: str) -> list[str]:
    out = [md_row("key", head, "unit", "what it is"), "|---|---|---|---|"]
    for key, v in rows:
        unit, what = KEYS.get(key, ("", ""))
        out.append(md_row(f"`{key}`", value_text(v), unit, what))
    return out


def parameter_sections(cfg: DatasetConfig) -> list[str]:
    """The drawn and the fixed parameters, each with its range (or value), unit and meaning."""
    why = unused(cfg)
    every = entries(cfg)
    drawn = [(k, v) for k, v in every if k not in why and is_drawn(k, v)]
    fixed = [(k, v) for k, v in every if k not in why and not is_drawn(k, v)]
    out = ["## Drawn parameters", "",
           "Each scene draws these, each from its own slot of `default_rng([seed, i])`: "
           "`[lo, hi]` uniform (integers inclusive), a choice with its weights, or a collider "
           "present with the probability given.", ""]
    out += _key_table(drawn, "drawn from") if drawn else ["(none: every scene is alike)"]
    out += ["", "## Fixed parameters", ""] + _key_table(fixed, "value")
    if why:
        out += ["", "Unused by this config's scenes (no scene reads them, defaults or not): "
                + "; ".join(f"`{k}` ({r})" for k, r in why.items()) + "."]
    return out + [""]


# ---------------------------------------------------------------------------- realised
def spread(values: list[float], fmt=sig3) -> str:
    """min, quartiles and max of what the sampled scenes drew (or the one value they share)."""
    q = np.percentile(np.asarray(values, dtype=float), [0, 25, 50, 75, 100])
    if q[0] == q[4]:
        return f"all {fmt(q[0])}"
    return (f"min {fmt(q[0])}, quartiles {fmt(q[1])} / {fmt(q[2])} / {fmt(q[3])}, "
            f"max {fmt(q[4])}")


def int_span(lo: float, hi: float) -> str:
    return f"{lo:.0f}" if lo == hi else f"{lo:.0f}-{hi:.0f}"


def span(lo: float, hi: float, fmt=sig3) -> str:
    """`lo to hi` (words, not a dash: the numbers may carry exponents), or the one value."""
    return fmt(lo) if fmt(lo) == fmt(hi) else f"{fmt(lo)} to {fmt(hi)}"


def grid_section(cfg: DatasetConfig, scenes: list[Scene]) -> list[str]:
    """Sizes the ranges allow, and what the config's scenes drew."""
    g = cfg.grid
    r, c, h = g.rows, g.cols, g.spacing
    w_lo = max(r.lo - 1, c.lo - 1) * h.lo
    w_hi = max(r.hi - 1, c.hi - 1) * h.hi
    return ["## Grid", "",
            f"- rows x cols: {int_span(r.lo, r.hi)} x {int_span(c.lo, c.hi)}; vertices "
            f"{int_span(r.lo * c.lo, r.hi * c.hi)}",
            f"- cloth width (the larger rest side, `max(rows - 1, cols - 1) * spacing`): "
            f"{span(w_lo, w_hi)} m",
            f"- drawn over the {len(scenes)} scenes: vertices "
            f"{spread([s.n_vertices for s in scenes], lambda x: f'{x:.0f}')}; width "
            f"{spread([s.width for s in scenes])} m", ""]


def time_section(cfg: DatasetConfig, scenes: list[Scene]) -> list[str]:
    """The time grid: step, steps, saved frames, simulated seconds."""
    t = cfg.time
    n, e = t.n_steps, t.save_every
    frames = [s.n_frames for s in scenes]
    return ["## Time grid", "",
            f"- dt = {num(t.dt)} s, n_steps = {value_text(n)}, save_every = {value_text(e)} "
            f"(a frame every {span(e.lo * t.dt, e.hi * t.dt, num)} s: "
            f"{span(1 / (e.hi * t.dt), 1 / (e.lo * t.dt))} frames per simulated second)",
            f"- simulated: {span(n.lo * t.dt, n.hi * t.dt, num)} s per scene",
            f"- frames per scene (`n_steps // save_every + 1`, steps 0 to n_steps): "
            f"{int_span(min(frames), max(frames))}; {sum(frames):,} over the dataset", ""]


def _k_spread(scenes: list[Scene]) -> list[str]:
    return [f"  - `k_struct` {spread([s.k_struct for s in scenes])} N/m",
            f"  - `k_shear` {spread([s.k_shear for s in scenes])} N/m",
            f"  - `k_bend` {spread([s.k_bend for s in scenes])} N/m",
            f"  - `mass` {spread([s.mass for s in scenes])} kg per vertex",
            f"  - spring damping `kd` {spread([s.spring_damping for s in scenes])} kg/s"]


def material_section(cfg: DatasetConfig, scenes: list[Scene]) -> list[str]:
    """The material: derived from a weight strain (with the stiffness it came to) or given."""
    m, h = cfg.material, cfg.grid.spacing
    if m.explicit:
        head = [f"Explicit material: `k_struct` {value_text(m.k_struct)}, `k_shear` "
                f"{value_text(m.k_shear)}, `k_bend` {value_text(m.k_bend)} N/m and `mass` "
                f"{value_text(m.mass)} kg per vertex, drawn as given (never lowered)."]
    else:
        head = [f"Realistic material: `k_struct` follows from the weight strain "
                f"{value_text(m.weight_strain)} and the weight the top springs carry (pin "
                f"pattern, size, mass); shear and bending are {value_text(m.shear_ratio)} and "
                f"{value_text(m.bend_ratio)} of it. Vertex mass = density "
                f"{value_text(m.density)} kg/m^2 x spacing^2 = "
                f"{span(m.density.lo * h.lo ** 2, m.density.hi * h.hi ** 2)} kg."]
    strain = (f"Provot strain limit {num(m.strain_limit)} (a safety net, "
              f"{m.strain_iterations} sweeps at most to {num(m.strain_tolerance)})"
              if m.strain_limit > 0 else "no strain limit")
    return (["## Material", ""] + head
            + ["", f"Global damping {value_text(m.damping)} 1/s; {strain}; a scene is "
               f"rejected past {num(m.max_stretch)}x rest length.", "",
               f"What the {len(scenes)} scenes drew:"] + _k_spread(scenes) + [""])


def _odds(choice: Choice) -> str:
    return ", ".join(f"`{n}` {100 * p:.0f}%" for n, p in options(choice))


def _counts(values: list[str]) -> str:
    return ", ".join(f"`{k}` {v}" for k, v in sorted(Counter(values).items()))


def scene_kinds_section(cfg: DatasetConfig, scenes: list[Scene]) -> list[str]:
    """Pins, wind, orientation and colliders: the odds, and what the scenes drew."""
    p_none = dict(options(cfg.pin.modes)).get("none", 0.0)
    p_ground = p_none + (1 - p_none) * cfg.ground.probability
    under = f"pinned {100 * cfg.ground.probability:.0f}%" + (", unpinned always" if p_none else "")
    n = len(scenes)
    return ["## Pins, wind, orientation, colliders", "",
            md_row("what", "odds", f"drawn over the {n} scenes"), "|---|---|---|",
            md_row("pin", _odds(cfg.pin.modes), _counts([s.pin for s in scenes])),
            md_row("wind", _odds(cfg.wind.modes), _counts([s.wind for s in scenes])),
            md_row("orientation", _odds(cfg.orientation.modes),
                 _counts([s.orientation for s in scenes])),
            md_row("sphere", f"{100 * cfg.sphere.probability:.0f}%",
                 f"{sum(s.sphere for s in scenes)} of {n}"),
            md_row("ground", f"{100 * p_ground:.0f}% ({under})",
                 f"{sum(s.ground for s in scenes)} of {n}"), ""]


def substeps_section(cfg: DatasetConfig, scenes: list[Scene]) -> list[str]:
    """How each scene's substeps are chosen, and how the truth's own accuracy is recorded."""
    t, cv = cfg.time, cfg.convergence
    worst, where = worst_substeps(cfg)
    sub = [s.substeps for s in scenes]
    rule = ("the fewest substeps of dt at which the material is stable" if t.substeps == "stable"
            else f"from the stable count, doubled until the truth at the last step moves at "
                 f"most {num(cv.target)} (rel_rmse) at twice the substeps, at most "
                 f"{cv.max_doublings} doublings (chosen while generating)")
    check = ("each scene is simulated again at twice its substeps and the difference "
             f"recorded in dataset.json (`truth_convergence`, about 2x the solve); scenes over "
             f"{num(cv.target)} are counted" if cv.check or t.substeps == "auto"
             else "off (`convergence.check = false`: dataset.json has no `truth_convergence`)")
    return ["## Substeps and truth convergence", "",
            f"- `time.substeps = \"{t.substeps}\"`: {rule}; stiffness and global damping use at "
            f"most {num(cfg.material.stability_margin)} of the stable substep",
            f"- stable substeps per dt: at most {worst} over the ranges ({where}; "
            f"`time.max_substeps` = {t.max_substeps}); drawn: {spread(sub, num)}, "
            f"mean {np.mean(sub):.2f}",
            f"- truth convergence: {check}", ""]


def size_section(cfg: DatasetConfig, scenes: list[Scene]) -> list[str]:
    """Disk, work and memory from the drawn scenes' sizes (`swatch generate`'s estimate)."""
    p = resources.plan(cfg, scenes)
    solves = resources.solves_per_scene(cfg)
    secs = p.seconds_one_rank / 2
    return ["## Size on disk and work", "",
            f"- shards: {cfg.n_shards} of {cfg.scenes_per_shard} scenes, `{cfg.compression}`; "
            f"per scene `x`, `v`, `a_pre` float32 (frames x vertices x 3 x 4 bytes x 3)",
            f"- raw: {human_bytes(p.raw_bytes)}; on disk about {human_bytes(p.disk_bytes)} "
            f"({cfg.compression} stores about {resources.FILTER_RATIO[cfg.compression]:.0%} of "
            f"the raw bytes)",
            f"- work: {p.vertex_substeps:.3g} vertex-substeps ({solves}x each scene's solve"
            f"{'' if solves == 1 else ': the truth and its check at twice the substeps'}), "
            f"about {wall(secs)} on 2 ranks at "
            f"the planning rate of {resources.VERTEX_SUBSTEPS_PER_SECOND:.0e} per second each"
            + (f" (self-collision counted {resources.SELF_COLLISION_COST:g}x)"
               if p.self_colliding else ""),
            f"- largest scene: {human_bytes(p.largest_memory)} of working memory", ""]


def wall(seconds: float) -> str:
    """A planning duration in the unit a reader plans in."""
    if seconds < 90:
        return f"{max(seconds, 1):.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


def how_section(cfg: DatasetConfig, shown: str, commands: list[str]) -> list[str]:
    """The commands that make and check the dataset (and those its config names)."""
    ours = [f"mpiexec -n 2 swatch generate {shown} --out data/{cfg.name}",
            f"swatch verify data/{cfg.name}"]
    out = ["## How to generate", "", "```bash", *ours, "```"]
    more = [c for c in commands if c not in ours]
    if more:
        out += ["", "The config's comment also names:", "", "```bash", *more, "```"]
    return out + [""]


# ---------------------------------------------------------------------------- the card
def draw(cfg: DatasetConfig) -> list[Scene]:
    """The config's scenes as the sampler draws them (no simulation)."""
    return [sample_scene(cfg, cfg.seed, i) for i in range(cfg.n_scenes)]


def summary_section(cfg: DatasetConfig, shown: str) -> list[str]:
    s = cfg.split
    about = " / ".join(f"{s[k] * cfg.n_scenes:,.0f}" for k in s)
    return [md_row("config", f"`{shown}`"), "|---|---|",
            md_row("name", f"`{cfg.name}`"), md_row("seed", str(cfg.seed)),
            md_row("scenes", f"{cfg.n_scenes:,} (scene i drawn from "
                   f"`default_rng([{cfg.seed}, i])`)"),
            md_row("split", f"train {num(s.train)}, val {num(s.val)}, test {num(s.test)} (by a "
                   f"hash of the scene index: about {about} scenes)"),
            md_row("format", f"version {FORMAT_VERSION}, `{cfg.compression}` shards"), ""]


def purpose_section(prose: list[str], commands: list[str]) -> list[str]:
    """The config's leading comment, verbatim but for its commands (under How to generate)."""
    if not any(t.strip() for t in prose):
        return ["## What it is for", "",
                "The config file has no leading comment block: it does not say.", ""]
    moved = (["", "(Its command lines are under [How to generate](#how-to-generate).)"]
             if commands else [])
    return ["## What it is for", "", "From the config's leading comment:", "",
            *[f"> {t}".rstrip() for t in prose], *moved, ""]


def regenerate_command(shown: str, name: str) -> str:
    return f"swatch card {shown} --out docs/datasets/{name}.md"


def card(config_path: str | Path, scenes: list[Scene] | None = None) -> str:
    """The Markdown card of the dataset config at `config_path` (the scenes drawn if not
    given). NotADatasetConfig for a TOML that is no dataset config, naming the file."""
    cfg = load_dataset_config(config_path)
    scenes = draw(cfg) if scenes is None else scenes
    shown = shown_path(config_path)
    prose, commands = purpose_lines(config_path)
    parts = [[f"# Dataset card: {cfg.name}", "",
              f"Generated from `{shown}` by `{regenerate_command(shown, cfg.name)}`; do not "
              "edit (tests/test_cards.py checks it against the config).", ""],
             summary_section(cfg, shown), purpose_section(prose, commands), parameter_sections(cfg),
             grid_section(cfg, scenes), time_section(cfg, scenes),
             material_section(cfg, scenes), scene_kinds_section(cfg, scenes),
             substeps_section(cfg, scenes), size_section(cfg, scenes),
             how_section(cfg, shown, commands)]
    return "\n".join(line for part in parts for line in part).rstrip("\n") + "\n"
