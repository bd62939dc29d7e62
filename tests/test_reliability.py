"""Resource limits, hostile files, full disks, shards for every HDF5 reader, batch examples.

Every refusal is checked through the real command line (one line on stderr, the right exit
status, nothing written) and every recovery by rerunning the same command.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
from jobctl import assert_nothing_half_written, hidden_temporaries
from mpirun import MPIEXEC, run_swatch

from swatch.core import h5safe
from swatch.factory.scene import Scene
from swatch.factory.shards import Dataset, write_dummy_dataset

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "jobs" / "tiny.toml"
DATA = Path(__file__).resolve().parent / "data"
T = 300


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """jobs/tiny.toml generated serially, and its default features."""
    root = tmp_path_factory.mktemp("rel")
    run_swatch(0, "generate", str(TINY), "--out", str(root / "data"), "--no-progress",
               timeout=T)
    run_swatch(0, "features", str(root / "data"), "--out", str(root / "feats"),
               "--no-progress", timeout=T)
    return root


def _errors(stderr: str, cmd: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith(f"swatch {cmd}: error:")]


# ---------------------------------------------------------------------------- estimates
HUGE = """
name = "huge"
n_scenes = 4
[grid]
rows = 4096
cols = 4096
[time]
n_steps = 1000000
save_every = 1
max_substeps = 100000
"""


@pytest.mark.parametrize("n", [0, 2])
def test_a_scene_beyond_memory_is_refused_in_one_line_before_anything_is_written(tmp_path, n):
    """4096 x 4096 vertices, 1,000,000 steps, every one saved: it used to die inside
    `simulate` with "Unable to allocate 366. TiB"."""
    cfg = tmp_path / "huge.toml"
    cfg.write_text(HUGE)
    out = tmp_path / "out"
    proc = run_swatch(n, "generate", str(cfg), "--out", str(out), check=False, timeout=T)
    assert proc.returncode == 2
    (line,) = _errors(proc.stderr, "generate")  # one line, from rank 0 only
    for key in ("grid.rows", "grid.cols", "time.n_steps", "time.save_every",
                "--max-scene-memory"):
        assert key in line
    assert "PiB" in line and "Traceback" not in proc.stderr
    assert not out.exists()


def test_the_estimate_is_printed_and_max_scene_memory_sets_the_limit(tmp_path):
    out = tmp_path / "d"
    proc = run_swatch(0, "generate", str(TINY), "--out", str(out), "--no-progress",
                      "--max-scene-memory", "1M", check=False, timeout=T)
    assert proc.returncode == 2 and "--max-scene-memory 1M" in proc.stderr
    proc = run_swatch(0, "generate", str(TINY), "--out", str(out), "--no-progress",
                      "--max-scene-memory", "64MiB", "--scenes", "2", timeout=T)
    est = re.search(r"estimate: 2 scenes, about ([\d.]+) (KiB|MiB) on disk", proc.stdout)
    assert est, proc.stdout
    disk = float(est.group(1)) * {"KiB": 1024, "MiB": 1 << 20}[est.group(2)]
    real = sum(p.stat().st_size for p in out.glob("shard-*.h5"))
    assert 0.7 < disk / real < 1.4  # the filter's measured ratio, within a wide margin
    proc = run_swatch(0, "generate", str(TINY), "--out", str(out), "--max-scene-memory",
                      "lots", check=False, timeout=T)
    assert proc.returncode == 2 and "expected a size" in proc.stderr


def test_the_time_estimate_counts_self_collision_at_its_measured_cost():
    """The same drawn scenes with self-collision on: the same vertex-substeps, the time
    estimate `SELF_COLLISION_COST` times, and the line says so."""
    from swatch.factory import resources
    from swatch.factory.config import load_config
    from swatch.factory.generate import sample_all

    off = load_config(TINY)
    on = off.replace(collision={"self": True})
    p_off, p_on = resources.plan(off, sample_all(off)), resources.plan(on, sample_all(on))
    assert p_on.vertex_substeps == p_off.vertex_substeps and p_on.self_colliding == off.n_scenes
    assert p_on.seconds_one_rank == pytest.approx(resources.SELF_COLLISION_COST
                                                  * p_off.seconds_one_rank, rel=1e-6)
    assert "self-collision counted 3x" in p_on.describe("gzip", 2)
    assert "self-collision" not in p_off.describe("gzip", 2)


def test_the_memory_estimate_bounds_a_scenes_measured_peak(tmp_path):
    """Peak RSS growth of `build_shard` on one scene (measured in a fresh process after a
    warm-up, the peak reset through /proc/self/clear_refs) stays within
    `factory.resources.scene_memory`, and is not far below it."""
    script = tmp_path / "peak.py"
    script.write_text(textwrap.dedent(f"""
        import json
        def status(key):
            for line in open("/proc/self/status"):
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
        from swatch.factory.config import load_config
        from swatch.factory.scene import Scene
        from swatch.factory.shards import build_shard
        from swatch.factory.resources import scene_memory
        cfg = load_config({{"name": "p", "n_scenes": 1, "scenes_per_shard": 1}})
        build_shard({str(tmp_path)!r}, cfg, 0, [Scene(rows=6, cols=6, n_steps=20,
                                                    save_every=2)])  # compile, warm up
        s = Scene(rows=20, cols=20, n_steps=2000, save_every=1, k_struct=5000.0,
                  k_shear=1000.0, k_bend=100.0)
        open("/proc/self/clear_refs", "w").write("5")  # peak RSS := current RSS
        base = status("VmRSS")
        rec = build_shard({str(tmp_path)!r}, cfg, 0, [s])
        assert rec["scenes"] == [0], rec["rejected"]
        peak = status("VmHWM")
        print(json.dumps({{"grew": peak - base,
                          "estimate": scene_memory(s.rows, s.cols, s.n_frames)}}))
    """))
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=T, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert 0.4 * r["estimate"] < r["grew"] <= r["estimate"], r


def test_features_beyond_the_limit_are_refused_naming_max_per_scene(tiny, tmp_path):
    out = tmp_path / "f"
    proc = run_swatch(0, "features", str(tiny / "data"), "--out", str(out), "--max-memory",
                      "2M", check=False, timeout=T)
    assert proc.returncode == 2
    (line,) = _errors(proc.stderr, "features")
    assert "--max-per-scene" in line and "features x 4 bytes" in line
    assert not out.exists()
    m = int(re.search(r"pass --max-per-scene (\d+)", line).group(1))
    run_swatch(0, "features", str(tiny / "data"), "--out", str(out), "--max-memory", "2M",
               "--max-per-scene", str(m), "--no-progress", timeout=T)
    assert (out / "stats.json").is_file()


def test_knn_gathered_rows_beyond_the_limit_are_refused_once_on_two_ranks(tiny, tmp_path):
    out = tmp_path / "knn"
    proc = run_swatch(2, "train", "knn", str(tiny / "feats"), "--out", str(out),
                      "--max-memory", "20M", check=False, timeout=T)
    assert proc.returncode == 2, proc.stderr[-2000:]
    (line,) = _errors(proc.stderr, "train")
    assert "--max-rows" in line and "gathers every train row" in line
    assert "Traceback" not in proc.stderr and not (out / "model.json").exists()


# ---------------------------------------------------------------------------- HDF5 readers
def test_a_default_shard_reads_the_same_through_the_hdf5_c_tools(tiny, tmp_path):
    """`h5dump` (Debian's hdf5-tools, the HDF5 C library's own reader, installed by
    jobs/test.sh) dumps a default shard's arrays with the values h5py reads; an `lzf` shard
    it cannot read (h5py's own filter 32000) - the reason deflate is the default."""
    h5dump = shutil.which("h5dump")
    assert h5dump, "h5dump missing: apt-get install hdf5-tools (jobs/test.sh installs it)"
    shard = tiny / "data" / "shard-00001.h5"
    with h5py.File(shard, "r") as f:
        x = f["scenes/000002/x"]
        assert x.compression == "gzip" and x.shuffle
        want = {n: f[f"scenes/000002/{n}"][()] for n in ("x", "v", "a_pre")}
    for name, arr in want.items():
        raw = tmp_path / f"{name}.bin"
        proc = subprocess.run([h5dump, "-d", f"/scenes/000002/{name}", "-b", "LE", "-o",
                               str(raw), str(shard)], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr
        got = np.fromfile(raw, dtype="<f4").reshape(arr.shape)
        assert np.array_equal(got, arr), name
    header = subprocess.run([h5dump, "-p", "-H", "-d", "/scenes/000002/x", str(shard)],
                            capture_output=True, text=True, timeout=60).stdout
    assert "COMPRESSION DEFLATE" in header and "SHUFFLE" in header
    lzf = write_dummy_dataset(tmp_path / "lzf", [Scene(rows=4, cols=4, n_steps=20,
                                                       save_every=5)], compression="lzf")
    proc = subprocess.run([h5dump, "-d", "/scenes/000000/x", "-b", "LE", "-o",
                           str(tmp_path / "lzf.bin"), str(lzf.path / "shard-00000.h5")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and (tmp_path / "lzf.bin").stat().st_size == 0


def test_an_in_memory_hdf5_image_is_the_file_hdf5_would_write(tmp_path):
    """Shards are built with the core driver and written by Python: same bytes as HDF5's
    own file writer, so nothing else about the format changed."""
    from swatch.core.atomic import hdf5_image

    def build(f):
        f.attrs["a"] = 1
        g = f.create_group("scenes", track_order=True)
        for k in range(3):
            d = np.arange(3000, dtype=np.float32).reshape(100, 10, 3) * (k + 1)
            g.create_dataset(f"{k}", data=d, chunks=(10, 10, 3), compression="gzip",
                             shuffle=True, track_times=False)

    with h5py.File(tmp_path / "disk.h5", "w", libver=("v110", "v110"), track_order=True) as f:
        build(f)
    image = hdf5_image(build, libver=("v110", "v110"), track_order=True)
    assert image == (tmp_path / "disk.h5").read_bytes()


# ---------------------------------------------------------------------------- hostile files
def _forge(ds_dir: Path, shard: str, edit) -> None:
    """Edit a shard with h5py and update dataset.json as a forger would (size, sha256)."""
    p = ds_dir / shard
    with h5py.File(p, "a") as f:
        edit(f)
    meta = json.loads((ds_dir / "dataset.json").read_text())
    for s in meta["shards"]:
        if s["name"] == shard:
            s["size"] = p.stat().st_size
            s["sha256"] = h5safe_sha(p)
    (ds_dir / "dataset.json").write_text(json.dumps(meta))


def h5safe_sha(p: Path) -> str:
    from swatch.core.atomic import sha256_file

    return sha256_file(p)


def _external_link(f):
    f["scenes"]["000002"]["spare"] = h5py.ExternalLink("/etc/other.h5", "/x")


def _virtual(f):
    g = f["scenes"]["000003"]
    shape = g["x"].shape
    del g["x"]
    layout = h5py.VirtualLayout(shape=shape, dtype="f4")
    layout[:] = h5py.VirtualSource("/tmp/elsewhere.h5", "x", shape=shape)
    g.create_virtual_dataset("x", layout)


@pytest.mark.parametrize("edit, what", [(_external_link, "external link"),
                                        (_virtual, "virtual dataset")])
def test_links_out_of_a_shard_are_refused_by_verify_and_by_readers(tiny, tmp_path, edit, what):
    d = tmp_path / "forged"
    shutil.copytree(tiny / "data", d)
    _forge(d, "shard-00001.h5", edit)
    proc = run_swatch(0, "verify", str(d), check=False, timeout=T)
    assert proc.returncode == 1
    bad = [ln for ln in proc.stdout.splitlines() if "shard-00001.h5" in ln]
    assert len(bad) == 1 and what in bad[0] and "unsafe" in bad[0]
    assert "shard-00000.h5" not in proc.stdout
    h5safe.forget()
    with pytest.raises(h5safe.UnsafeFileError, match=f"shard-00001.h5.*{what}"):
        Dataset(d).read_scene(2)
    proc = run_swatch(0, "features", str(d), "--out", str(tmp_path / "f"), check=False,
                      timeout=T)
    assert proc.returncode != 0 and what in proc.stderr and "shard-00001.h5" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_shard_that_is_a_symbolic_link_is_named_as_one_and_redone(tiny, tmp_path):
    """A shard replaced by a symbolic link used to be called "truncated" (the link's target
    was smaller) or, to an identical copy elsewhere, pass unseen. Links are refused, not
    followed: `verify`, readers and `features` say it is a link (and to what), and `generate`
    redoes the shard as a regular file, leaving the link's target alone."""
    d = tmp_path / "linked"
    shutil.copytree(tiny / "data", d)
    elsewhere = tmp_path / "elsewhere.h5"
    shutil.copy(d / "shard-00001.h5", elsewhere)
    links = {"shard-00001.h5": d / "shard-00000.h5",  # smaller: it read as "truncated"
             "shard-00002.h5": elsewhere,  # the same bytes, outside the dataset
             "shard-00003.h5": tmp_path / "gone.h5"}  # dangling
    for name, target in links.items():
        (d / name).unlink()
        (d / name).symlink_to(target)
    proc = run_swatch(0, "verify", str(d), check=False, timeout=T)
    assert proc.returncode == 1
    for name, target in links.items():
        (line,) = [ln for ln in proc.stdout.splitlines() if name in ln]
        assert f"{name}: a symbolic link to {target}" in line and "truncated" not in line
    assert "does not exist" in proc.stdout and "shard-00000.h5: " not in proc.stdout
    h5safe.forget()
    with pytest.raises(h5safe.UnsafeFileError, match="shard-00002.h5.*symbolic link to"):
        Dataset(d).read_scene(4)
    proc = run_swatch(0, "features", str(d), "--out", str(tmp_path / "f"), check=False,
                      timeout=T)
    assert proc.returncode != 0 and "a symbolic link to" in proc.stderr
    assert "Traceback" not in proc.stderr
    ref = elsewhere.read_bytes()
    proc = run_swatch(0, "generate", str(TINY), "--out", str(d), "--no-progress", timeout=T)
    assert "(3 written, 1 already complete)" in proc.stdout
    assert not any((d / name).is_symlink() for name in links)
    assert elsewhere.read_bytes() == ref and not (tmp_path / "gone.h5").exists()
    for p in (tiny / "data").glob("shard-*.h5"):
        assert (d / p.name).read_bytes() == p.read_bytes()


def test_a_file_that_hangs_the_hdf5_library_is_refused_not_waited_for(tiny, tmp_path,
                                                                      monkeypatch):
    """tests/data/hdf5_endless_loop.h5: a 15 kB shard with 4 bytes changed, found by
    fuzzing; opening it sends HDF5 2.0 (h5py 3.16) into an endless loop. The child process
    is given SWATCH_PROBE_TIMEOUT seconds, then killed, and the file named."""
    d = tmp_path / "hang"
    shutil.copytree(tiny / "data", d)
    target = d / "shard-00002.h5"
    shutil.copy(DATA / "hdf5_endless_loop.h5", target)
    meta = json.loads((d / "dataset.json").read_text())
    for s in meta["shards"]:
        if s["name"] == target.name:
            s["size"], s["sha256"] = target.stat().st_size, h5safe_sha(target)
    (d / "dataset.json").write_text(json.dumps(meta))
    monkeypatch.setenv("SWATCH_PROBE_TIMEOUT", "5")
    h5safe.forget()
    with pytest.raises(h5safe.UnsafeFileError, match="shard-00002.h5.*did not finish"):
        Dataset(d).read_scene(4)
    proc = run_swatch(0, "verify", str(d), check=False, timeout=T)
    assert proc.returncode == 1 and "shard-00002.h5: unsafe" in proc.stdout


def test_a_crash_in_the_child_becomes_an_error_naming_the_file(tmp_path, monkeypatch):
    """The parent side of a crash. No input that crashes HDF5 2.0 was found by fuzzing (it
    found the endless loop above), so the child here is the real reader wrapped to die by a
    real SIGSEGV (reading address 0) when it meets one file: the error names that file and
    the next file gets a new child."""
    child = tmp_path / "crashing_reader.py"
    child.write_text(textwrap.dedent("""
        import ctypes, sys
        import swatch.core.h5probe as p
        real = p.probe
        def probe(path):
            if path.endswith("crash-me.h5"):
                ctypes.string_at(0)
            return real(path)
        p.probe = probe
        sys.exit(p.main())
    """))
    monkeypatch.setattr(h5safe, "CHILD", (sys.executable, str(child)))
    monkeypatch.setitem(h5safe._child, "proc", None)
    bad = tmp_path / "crash-me.h5"
    with h5py.File(bad, "w") as f:
        f["x"] = np.arange(3)
    with pytest.raises(h5safe.UnsafeFileError, match="crash-me.h5.*crashed \\(SIGSEGV\\)"):
        h5safe.check(bad)
    ok = tmp_path / "ok.h5"
    with h5py.File(ok, "w") as f:
        f["x"] = np.arange(3)
    h5safe.check(ok)  # a new child serves the next file
    assert h5safe.is_trusted(ok) and not h5safe.is_trusted(bad)
    h5safe._stop_child(h5safe._child["proc"])


# ---------------------------------------------------------------------------- versions
def test_model_json_records_versions_and_refuses_another_sklearn(tmp_path, monkeypatch,
                                                                  capsys):
    import sklearn

    from swatch.models.pervertex.forest import ForestRegressor
    from swatch.models.store import ModelError, load_model, save_model

    rng = np.random.default_rng(0)
    X, Y = rng.normal(size=(200, 4)), rng.normal(size=(200, 3))
    save_model(tmp_path / "m", ForestRegressor(n_estimators=2, max_depth=3).fit(X, Y))
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    assert meta["libraries"]["scikit-learn"] == sklearn.__version__
    assert meta["libraries"]["numpy"] == np.__version__ and meta["libraries"]["python"]
    ref = load_model(tmp_path / "m").predict(X)
    meta["libraries"]["scikit-learn"] = "0.24.2"
    (tmp_path / "m" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match=f"scikit-learn 0.24.2, this is {sklearn.__version__}"):
        load_model(tmp_path / "m")
    monkeypatch.setenv("SWATCH_ALLOW_SKLEARN_MISMATCH", "1")
    assert np.array_equal(load_model(tmp_path / "m").predict(X), ref)
    assert "loading it anyway" in capsys.readouterr().err


# ---------------------------------------------------------------------------- full disk
@contextlib.contextmanager
def small_filesystem(path: Path, size: str):
    """A tmpfs of `size` mounted at `path` (root only); yields a remount function, or None
    when mounting is not allowed here (the caller then limits file sizes instead)."""
    path.mkdir(parents=True)
    ok = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                        capture_output=True).returncode == 0
    try:
        yield (lambda new: subprocess.run(["mount", "-o", f"remount,size={new}", str(path)],
                                          check=True)) if ok else None
    finally:
        if ok:
            subprocess.run(["umount", "-l", str(path)], check=False)


def test_a_full_disk_ends_with_one_line_and_the_rerun_with_space_resumes(tiny, tmp_path):
    mnt = tmp_path / "mnt"
    with small_filesystem(mnt, "1400k") as remount:
        out = mnt / "d"
        cmd = [sys.executable, "-m", "swatch", "generate", str(TINY), "--out", str(out),
               "--no-progress"]
        if remount is None:  # no tmpfs here: a file size limit makes the write fail instead
            cmd = ["bash", "-c", 'ulimit -f 600 && exec "$@"', "_", *cmd]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=T)
        assert proc.returncode == 1, proc.stderr[-2000:]
        (line,) = _errors(proc.stderr, "generate")
        assert "shard-" in line and str(out) in line and "rerun the same command" in line
        assert ("free at least" in line or "free space on" in line or "ulimit" in line)
        assert "Traceback" not in proc.stderr
        assert not hidden_temporaries(out)
        assert_nothing_half_written(out)
        kept = sorted(p.name for p in out.glob("shard-*.json"))
        assert not (out / "dataset.json").exists()
        if remount is not None:
            remount("16m")
        else:
            cmd = cmd[4:]  # the same command without the size limit
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=T)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert f"{len(kept)} already complete" in proc.stdout
        for p in (tiny / "data").glob("shard-*.h5"):
            assert (out / p.name).read_bytes() == p.read_bytes()
        assert (out / "dataset.json").read_bytes() == (tiny / "data" / "dataset.json").read_bytes()


def test_a_full_disk_on_two_ranks_names_the_file_and_the_rerun_resumes(tiny, tmp_path):
    """Feature shards (about 15 MB each) onto a 24 MB tmpfs: the rank whose shard does not
    fit names it and ends the job; the rerun with space clears what the aborted ranks left
    and ends with the reference bytes. Without tmpfs, `ulimit -f` on one rank does it (MPICH
    cannot start two ranks under a file size limit: its shared-memory files exceed it)."""
    mnt = tmp_path / "mnt"
    with small_filesystem(mnt, "24m") as remount:
        out = mnt / "f"
        args = ["features", str(tiny / "data"), "--out", str(out), "--no-progress"]
        if remount is not None:
            cmd = [str(MPIEXEC), "-n", "2", sys.executable, "-m", "mpi4py", "-m", "swatch",
                   *args]
        else:
            cmd = ["bash", "-c", 'ulimit -f 4000 && exec "$@"', "_", sys.executable, "-m",
                   "swatch", *args]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=T,
                              env=dict(os.environ, OMP_NUM_THREADS="1"))
        assert proc.returncode != 0
        # each rank that hit the full disk says so once and stops there: no rank goes on to
        # a second, misleading error (it did when MPI_Abort returned on the aborting rank)
        lines = [ln for ln in proc.stderr.splitlines() if "error" in ln]
        pattern = r"(\[rank [01]/2\]|swatch features:) error: .*features-\d{5}\.h5: " \
                  r"(no space left|file too large)"
        assert 1 <= len(lines) <= 2 and all(re.match(pattern, ln) for ln in lines), \
            proc.stderr[-2000:]
        assert "Traceback" not in proc.stderr and not (out / "features.json").exists()
        assert not (out / ".swatch.lock").exists()  # released by the rank that aborted
        assert_nothing_half_written(out)
        if remount is not None:
            remount("256m")
            run_swatch(2, *args, timeout=T)
        else:
            run_swatch(0, *args, timeout=T)
        assert not hidden_temporaries(out)
        for p in (tiny / "feats").iterdir():
            assert (out / p.name).read_bytes() == p.read_bytes(), p.name


# ---------------------------------------------------------------------------- batch jobs
@pytest.mark.parametrize("name", ["generate.sbatch", "pipeline.sbatch"])
def test_the_slurm_examples_ask_for_a_warning_signal_and_requeue(name):
    text = (ROOT / "jobs" / name).read_text()
    assert re.search(r"^#SBATCH --signal=(B:)?(USR1|TERM)@\d+$", text, re.M)
    assert re.search(r"^#SBATCH --requeue$", text, re.M)
    assert "-eq 75" in text and "scontrol requeue" in text  # resumes in a new job
    assert subprocess.run(["bash", "-n", str(ROOT / "jobs" / name)]).returncode == 0
