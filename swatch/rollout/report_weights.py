"""The weights of the models a report recommends, beside the report.

A committed report should let a reader run what it recommends: every learned method on a
dataset's Pareto front has its model directory copied into `REPORT/models/<name>/` when the
directory is small (under `LIMIT_BYTES`, 5 MB: the spring laws, forcenets and linear models
are kilobytes), and is listed as too large (to be published as a release artifact) otherwise.
A method whose directory is not on this machine is listed as missing.

The copy is portable: the run's bookkeeping (`.stage.json`, the command line of the run that
made it) stays behind, and every path in `model.json` under the run's output directory (the
model's `OUT/models/<name>` two levels up) is written relative to it (`data/train`, not this
machine's absolute path); paths elsewhere are kept.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

#: model directories up to this size are copied into the report
LIMIT_BYTES = 5 * 1024 * 1024


#: files of a model directory a report does not carry (a run's bookkeeping)
LEFT_BEHIND = (".stage.json",)


def _relative(value, root: str):
    """`value` (a model.json document) with strings under `root` made relative to it."""
    if isinstance(value, dict):
        return {k: _relative(v, root) for k, v in value.items()}
    if isinstance(value, list):
        return [_relative(v, root) for v in value]
    if isinstance(value, str) and value.startswith(root + "/"):
        return value[len(root) + 1:]
    return value


def _portable(model_dir: Path, root: Path) -> None:
    """Rewrite `model_dir/model.json` with the paths under `root` relative to it."""
    meta = model_dir / "model.json"
    doc = json.loads(meta.read_text())
    rel = _relative(doc, str(root))
    if rel != doc:
        meta.write_text(json.dumps(rel, indent=1, sort_keys=True) + "\n")


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def publish(ev, out: Path, names: list[str], limit: int = LIMIT_BYTES) -> list[str]:
    """Copy the model directories of `names` (learned methods) into `out/models/`; the
    README lines that say what was copied, what was too large and what was missing."""
    lines = []
    for name in names:
        m = ev.methods.get(name) or {}
        if m.get("kind") != "learned":
            continue
        src = Path(str(m.get("spec", "")))
        if not (src / "model.json").is_file():
            lines.append(f"- `{name}`: model directory `{src}` not on this machine; not "
                         "copied")
            continue
        size = _size(src)
        if size > limit:
            lines.append(f"- `{name}`: {size / 2**20:.1f} MB, over the {limit / 2**20:.0f} "
                         "MB a report carries: publish it as a release artifact")
            continue
        dest = out / "models" / name
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".tmp", dir=dest.parent))
        shutil.copytree(src, tmp, dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns(*LEFT_BEHIND))
        _portable(tmp, src.resolve().parent.parent)
        if dest.exists():
            shutil.rmtree(dest)
        tmp.rename(dest)  # whole or not at all
        lines.append(f"- `{name}`: [`models/{name}/`](models/{name}/model.json) "
                     f"({size / 1024:.0f} KB)")
    return lines
