"""`swatch card CONFIG [--out FILE.md]`: a dataset config's one-page card (what it varies and
from what range, sizes, time grid, material, colliders, disk, how to make it), generated from
the config itself (`swatch.factory.card`) so it cannot drift.

`swatch card --all [JOBS] [--out DIR]` writes the card of every dataset config in JOBS
(default `jobs`) to `DIR/<name>.md` (default `docs/datasets`) and the index `DIR/README.md`;
TOML files that are not dataset configs (pipeline and experiment files) are listed there as
such. `--check` writes nothing and exits 1 naming every card that differs from its config now.
Cheap: the scenes are drawn, never simulated.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from swatch.core.errors import human_bytes
from swatch.factory import card as cards
from swatch.factory import resources
from swatch.factory.config import ConfigError, DatasetConfig
from swatch.factory.scene import Scene

#: a dataset config, as the index lists it: its path, the config and its drawn scenes
Entry = tuple[Path, DatasetConfig, list[Scene]]
REGENERATE = "swatch card --all jobs --out docs/datasets"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swatch card",
        description="Print a dataset config's one-page Markdown card, generated from the "
                    "config (every drawn parameter with its range, the fixed ones, sizes, time "
                    "grid, material, colliders, disk estimate, how to generate it). With --all, "
                    "write the card of every dataset config in a folder and their index.",
        epilog=f"examples: swatch card jobs/tiny.toml; {REGENERATE} (from the repository root)")
    p.add_argument("config", nargs="?", default=None, metavar="CONFIG",
                   help="dataset config (TOML); with --all, the folder of configs (default jobs)")
    p.add_argument("--out", default=None, metavar="PATH",
                   help="write the card here instead of printing it; with --all, the folder "
                        "of cards (default docs/datasets)")
    p.add_argument("--all", action="store_true",
                   help="every dataset config in the folder: DIR/<name>.md and DIR/README.md")
    p.add_argument("--check", action="store_true",
                   help="with --all: write nothing; exit 1 naming each card that is out of date")
    return p


def catalog(jobs: Path) -> tuple[list[Entry], list[tuple[Path, str]]]:
    """The dataset configs among `jobs/*.toml` (with their scenes), and the other TOML files
    with why they are not one. A dataset config with a bad key is an error, not skipped."""
    datasets: list[Entry] = []
    others: list[tuple[Path, str]] = []
    for path in sorted(Path(jobs).glob("*.toml")):
        try:
            cfg = cards.load_dataset_config(path)
        except cards.NotADatasetConfig as exc:
            others.append((path, exc.reason))
            continue
        datasets.append((path, cfg, cards.draw(cfg)))
    names = [cfg.name for _, cfg, _ in datasets]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"name: {twice[0]!r} is the name of more than one config in {jobs}: "
                          "their cards would overwrite each other")
    return datasets, others


def index_row(path: Path, cfg: DatasetConfig, scenes: list[Scene]) -> str:
    """One line of the index: what for, scenes, sizes."""
    prose, _ = cards.purpose_lines(path)
    what = cards.first_sentence(prose, cfg.name) or "(the config does not say)"
    g, t = cfg.grid, cfg.time
    verts = [s.n_vertices for s in scenes]
    frames = [s.n_frames for s in scenes]
    disk = resources.plan(cfg, scenes).disk_bytes
    return cards.md_row(
        f"[{cfg.name}]({cfg.name}.md)", what.replace("|", "\\|"), f"{cfg.n_scenes:,}",
        f"{cards.int_span(g.rows.lo, g.rows.hi)} x {cards.int_span(g.cols.lo, g.cols.hi)} "
        f"({cards.int_span(min(verts), max(verts))} vertices)",
        cards.span(t.n_steps.lo * t.dt, t.n_steps.hi * t.dt, cards.num) + " s",
        cards.int_span(min(frames), max(frames)), f"about {human_bytes(disk)}")


def index(datasets: list[Entry], others: list[tuple[Path, str]]) -> str:
    """docs/datasets/README.md: one line per dataset, the other TOML files, how cards are made."""
    lines = ["# Dataset cards", "",
             "One page per dataset config shipped in `jobs/`, generated from the config itself "
             "(`swatch card`): what each is for, what its scenes draw and from what range, "
             "sizes, time grid, material, colliders, disk and how to generate it. Do not edit "
             f"these pages: regenerate them (`{REGENERATE}`).", "",
             cards.md_row("dataset", "what it is for", "scenes", "rows x cols", "simulated",
                        "frames", "on disk (estimate)"), "|---|---|---|---|---|---|---|"]
    lines += [index_row(*e) for e in datasets]
    if others:
        lines += ["", "Not dataset configs (no card): "
                  + "; ".join(f"`{cards.shown_path(p)}` ({why})" for p, why in others) + "."]
    lines += ["", "## How cards are made", "",
              "- `swatch card CONFIG [--out FILE.md]` (or `swatch.factory.card.card(path)`) "
              "builds a card from the parsed config (`swatch.factory.config.load_config`, so "
              "defaults count) and from the scenes the sampler draws for it (no simulation: "
              "the realised sizes, materials, pins and colliders over the config's `n_scenes`). "
              "Only \"what it is for\" comes from the file's text: its leading comment block, "
              "verbatim without its command lines (those go under \"How to generate\").",
              "- A TOML file is a dataset config when the dataset config loader accepts it; "
              "pipeline and experiment files are named as not one, a dataset config with a bad "
              "key fails with that key.",
              f"- After changing, adding or removing a config in `jobs/`, run `{REGENERATE}` "
              "from the repository root (it rewrites every card and this page; `--check` only "
              "compares). `tests/test_cards.py` fails, naming that command, when a card differs "
              "from what `swatch card` makes now, or a card has no config.",
              "- Disk sizes are `swatch generate`'s estimate (raw float32 `x`, `v`, `a_pre` of "
              "every saved frame of every drawn scene times the filter's measured ratio); the "
              "work is vertex-substeps at the planning rate of 5e6 per second per rank, a "
              "self-colliding scene's counted 3x (measured 2-5x)."]
    return "\n".join(lines) + "\n"


def expected(jobs: Path, out: Path) -> dict[Path, str]:
    """Every file `--all` writes under `out`, with its text."""
    datasets, others = catalog(jobs)
    files = {out / f"{cfg.name}.md": cards.card(path, scenes) for path, cfg, scenes in datasets}
    files[out / "README.md"] = index(datasets, others)
    return files


def stale(files: dict[Path, str], out: Path) -> list[str]:
    """Cards that differ from what they would be now, are missing, or have no config."""
    bad = [f"{p}: out of date" if p.exists() else f"{p}: missing"
           for p, text in files.items() if not p.exists() or p.read_text() != text]
    bad += [f"{p}: no config in jobs/ makes it" for p in sorted(out.glob("*.md"))
            if p not in files]
    return bad


def write_all(jobs: Path, out: Path, check: bool) -> int:
    files = expected(jobs, out)
    if check:
        bad = stale(files, out)
        for line in bad:
            print(line)
        if bad:
            print(f"regenerate: {REGENERATE}")
        return 1 if bad else 0
    out.mkdir(parents=True, exist_ok=True)
    for p, text in files.items():
        p.write_text(text)
    print(f"{len(files)} pages in {out}: " + ", ".join(p.name for p in files))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.all:
            return write_all(Path(args.config or "jobs"), Path(args.out or "docs/datasets"),
                             args.check)
        if args.config is None or args.check:
            build_parser().error("give CONFIG (or --all [JOBS]; --check goes with --all)")
        text = cards.card(args.config)
    except ConfigError as exc:
        print(f"swatch card: error: {exc}", file=sys.stderr)
        return 2
    if args.out:
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
