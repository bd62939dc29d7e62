"""`swatch generate` / `swatch verify` as real jobs: serial and real mpiexec, always timed out."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest
from mpirun import MPIEXEC, run_swatch

from swatch.factory.shards import Dataset

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "jobs" / "tiny.toml"
TIMEOUT = 180

def _hashes(d: Path) -> list[tuple[str, str]]:
    return [(s["name"], s["sha256"]) for s in json.loads((d / "dataset.json").read_text())
            ["shards"]]


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def serial_tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "tiny-1"
    proc = run_swatch(0, "generate", str(TINY), "--out", str(out), "--no-progress",
                      timeout=TIMEOUT)
    assert "8 scenes accepted" in proc.stdout
    assert "truth convergence (rel_rmse to the truth at twice the substeps, 8 scenes)" in \
        proc.stdout
    return out


@pytest.mark.parametrize("n", [2, 4])
def test_shards_byte_identical_for_any_rank_count(serial_tiny, tmp_path, n):
    out = tmp_path / f"tiny-{n}"
    proc = run_swatch(n, "generate", str(TINY), "--out", str(out), timeout=TIMEOUT)
    assert f"on {n} rank(s)" in proc.stdout
    assert _hashes(out) == _hashes(serial_tiny)
    assert len(_hashes(out)) == 4
    assert (out / "dataset.json").read_bytes() == (serial_tiny / "dataset.json").read_bytes()
    for name, _ in _hashes(out):
        assert (out / name).read_bytes() == (serial_tiny / name).read_bytes()
    assert "scene/s" in proc.stderr  # rank 0's progress bar


def test_self_collision_and_its_rejections_are_the_same_on_any_rank_count(tmp_path):
    """jobs/contact.toml at 16-20 a side, 1,500 steps: cloths fold onto themselves (contacts),
    one passes through itself and is rejected; 1 and 2 ranks write the same bytes and the
    same rejection record."""
    from swatch.factory.selfcollide import contact_flags

    text = (ROOT / "jobs" / "contact.toml").read_text()
    for a, b in (("n_scenes = 128", "n_scenes = 8"),
                 ("scenes_per_shard = 8", "scenes_per_shard = 2"),
                 ("rows = [16, 48]", "rows = [16, 20]"), ("cols = [16, 48]", "cols = [16, 20]"),
                 ("n_steps = 2000", "n_steps = 1500")):
        assert a in text
        text = text.replace(a, b)
    cfg = _write(tmp_path / "contact.toml", text + "\n[convergence]\ncheck = false\n")
    outs = [tmp_path / f"c{n}" for n in (1, 2)]
    for n, out in zip((0, 2), outs, strict=True):
        run_swatch(n, "generate", str(cfg), "--out", str(out), "--no-progress", timeout=TIMEOUT)
    assert (outs[0] / "dataset.json").read_bytes() == (outs[1] / "dataset.json").read_bytes()
    for name, _ in _hashes(outs[0]):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes()
    ds = Dataset(outs[0])
    assert any("passed through itself" in why for why in ds.rejected.values())
    touching = 0
    for i in ds.scene_indices:
        sd = ds.read_scene(i)
        s = sd.scene
        touching += any(contact_flags(x, s.rows, s.cols, s.thickness).any() for x in sd.x)
    assert touching >= 1


def test_generated_dataset_reads_back(serial_tiny):
    ds = Dataset(serial_tiny)
    assert len(ds) == 8 and ds.scene_indices == list(range(8))
    cfg = ds.config
    for sd in ds:
        s = sd.scene
        assert s.seed == cfg.seed
        assert sd.x.shape == (s.n_frames, s.rows * s.cols, 3)
        assert cfg.grid.rows.lo <= s.rows <= cfg.grid.rows.hi
        assert 1.0 < sd.gt_max_stretch < 1.5  # realistic material: tens of percent at most
    tc = ds.meta["truth_convergence"]  # each scene against itself at twice the substeps
    assert [q["index"] for q in tc["scenes"]] == list(range(8)) and tc["scenes_failed"] == 0
    assert all(0 < q["rel_diff_at"]["100"] <= q["rel_diff_max"] < 0.1 for q in tc["scenes"])
    with h5py.File(serial_tiny / "shard-00001.h5", "r") as f:
        assert list(f["scenes"].keys()) == ["000002", "000003"]
        assert f.attrs["first"] == 2 and f.attrs["stop"] == 4


def test_rerun_of_a_complete_dataset_skips_everything(serial_tiny):
    before = (serial_tiny / "dataset.json").read_bytes()
    proc = run_swatch(0, "generate", str(TINY), "--out", str(serial_tiny), "--no-progress",
                      timeout=TIMEOUT)
    assert "(0 written, 4 already complete)" in proc.stdout
    assert (serial_tiny / "dataset.json").read_bytes() == before


def test_verify_cli_and_damage_then_resume(serial_tiny, tmp_path):
    import shutil

    d = tmp_path / "damaged"
    shutil.copytree(serial_tiny, d)
    assert run_swatch(0, "verify", str(d), timeout=TIMEOUT).returncode == 0
    p2, p3 = d / "shard-00002.h5", d / "shard-00003.h5"
    with open(p2, "r+b") as fh:
        fh.truncate(p2.stat().st_size // 2)
    data = bytearray(p3.read_bytes())
    data[-5] ^= 0xFF
    p3.write_bytes(bytes(data))
    n = 2
    proc = run_swatch(n, "verify", str(d), check=False, timeout=TIMEOUT)
    assert proc.returncode == 1
    assert "shard-00002.h5: truncated" in proc.stdout
    assert "shard-00003.h5: altered" in proc.stdout
    assert "shard-00000.h5" not in proc.stdout and "shard-00001.h5" not in proc.stdout
    # a rerun redoes exactly the damaged shards
    proc = run_swatch(0, "generate", str(TINY), "--out", str(d), "--no-progress",
                      timeout=TIMEOUT)
    assert "(2 written, 2 already complete)" in proc.stdout
    assert _hashes(d) == _hashes(serial_tiny)
    assert run_swatch(0, "verify", str(d), "--deep", timeout=TIMEOUT).returncode == 0


def _slow_config(tmp_path: Path) -> Path:
    """Six one-scene shards, each long enough that a kill lands mid-run."""
    text = TINY.read_text()
    text = text.replace("n_scenes = 8", "n_scenes = 6").replace("scenes_per_shard = 2",
                                                              "scenes_per_shard = 1")
    text = text.replace("n_steps = 400", "n_steps = 12000").replace("save_every = 4",
                                                                  "save_every = 200")
    text = text.replace("rows = [8, 14]", "rows = 16").replace("cols = [8, 14]", "cols = 16")
    return _write(tmp_path / "slow.toml", text)


def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path):
    cfg = _slow_config(tmp_path)
    ref = tmp_path / "ref"
    run_swatch(0, "generate", str(cfg), "--out", str(ref), "--no-progress", timeout=TIMEOUT)
    out = tmp_path / "killed"
    cmd = [str(MPIEXEC), "-n", "2", sys.executable, "-m", "mpi4py", "-m", "swatch", "generate",
           str(cfg), "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + TIMEOUT
        while not list(out.glob("shard-*.json")):
            assert proc.poll() is None, "the run ended before its first shard completed"
            assert time.monotonic() < deadline, "no shard completed in time"
            time.sleep(0.005)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert not (out / "dataset.json").exists(), "the run finished before the kill"
    done = len(list(out.glob("shard-*.json")))
    assert 1 <= done < 6
    proc = run_swatch(2, "generate", str(cfg), "--out", str(out), "--no-progress",
                      timeout=TIMEOUT)
    # every shard the killed run completed is kept, the rest are redone
    assert f"({6 - done} written, {done} already complete)" in proc.stdout
    assert (out / "dataset.json").read_bytes() == (ref / "dataset.json").read_bytes()
    assert not list(out.glob(".*tmp")), "the killed run's temporary shard was left behind"
    assert run_swatch(0, "verify", str(out), timeout=TIMEOUT).returncode == 0


def test_unstable_scenes_are_rejected_and_absent(tmp_path):
    text = TINY.read_text()
    text = text.replace("strain_limit = 0.1 ", "strain_limit = 0.0 ")
    text = text.replace("max_stretch = 3.0 ", "max_stretch = 1.08 ")
    text = text.replace("perturbation = [0.0, 0.05]", "perturbation = 0.0")
    cfg = _write(tmp_path / "fragile.toml", text)
    out = tmp_path / "fragile"
    proc = run_swatch(2, "generate", str(cfg), "--out", str(out), "--no-progress",
                      timeout=TIMEOUT)
    meta = json.loads((out / "dataset.json").read_text())
    rejected = {r["index"]: r for r in meta["rejected"]}
    accepted = {i for s in meta["shards"] for i in s["scenes"]}
    assert rejected and accepted, (rejected, accepted)
    assert not rejected.keys() & accepted
    assert rejected.keys() | accepted == set(range(8))
    assert f"{len(rejected)} rejected" in proc.stdout
    for r in rejected.values():
        assert "stretched" in r["reason"] and r["step"] >= 0
        with h5py.File(out / f"shard-{r['shard']:05d}.h5", "r") as f:
            assert f"{r['index']:06d}" not in f["scenes"]
    ds = Dataset(out)
    assert ds.scene_indices == sorted(accepted)
    assert [sd.index for sd in ds] == sorted(accepted)


def test_failure_on_one_rank_ends_the_job_with_its_message(tmp_path):
    out = tmp_path / "broken"
    (out / "shard-00001.h5").mkdir(parents=True)  # the rename onto it must fail
    proc = run_swatch(2, "generate", str(TINY), "--out", str(out), "--no-progress",
                      check=False, timeout=TIMEOUT)
    assert proc.returncode != 0
    assert "error" in proc.stderr and "shard-00001.h5" in proc.stderr
    assert "[rank " in proc.stderr
    assert not (out / "dataset.json").exists()


@pytest.mark.parametrize("n", [0, 2])
def test_config_errors_name_the_key(tmp_path, n):
    bad = _write(tmp_path / "bad.toml", TINY.read_text().replace("[wind]", "[wind]\nspeeed = 3"))
    proc = run_swatch(n, "generate", str(bad), "--out", str(tmp_path / "o"), check=False,
                      timeout=TIMEOUT)
    assert proc.returncode == 2
    assert "wind.speeed: unknown key" in proc.stderr
    assert proc.stderr.count("wind.speeed") == 1  # rank 0 speaks, once
    assert not (tmp_path / "o").exists()


def test_foreign_dataset_is_refused_not_overwritten(serial_tiny):
    before = _hashes(serial_tiny)
    proc = run_swatch(0, "generate", str(TINY), "--out", str(serial_tiny), "--seed", "5",
                      "--no-progress", check=False, timeout=TIMEOUT)
    assert proc.returncode == 2 and "different config" in proc.stderr
    assert _hashes(serial_tiny) == before


@pytest.mark.mpi(min_size=2)
@pytest.mark.timeout(120)
def test_generate_in_process_matches_one_rank(tmp_path):
    """The library call under pytest-mpi: N ranks and COMM_SELF write the same bytes."""
    from mpi4py import MPI

    from swatch.factory.config import load_config
    from swatch.factory.generate import generate

    comm = MPI.COMM_WORLD
    root = Path(comm.bcast(str(tmp_path), root=0))
    cfg = load_config(TINY).replace(n_scenes=5)
    res = generate(cfg, root / "many", comm, progress=False)
    assert res.built == cfg.n_shards and res.accepted + res.rejected == 5
    if comm.Get_rank() == 0:
        one = generate(cfg, root / "one", MPI.COMM_SELF, progress=False)
        assert one.built == cfg.n_shards
        assert _hashes(root / "many") == _hashes(root / "one")
    comm.Barrier()
