"""Fault injection through the real CLI (issue 13): concurrent runs on one directory, SIGKILL,
a full or read-only output, resume with a changed config, a multirun with output.dir, file modes,
and every bad input of the issue as one line with exit status 2 before anything is computed.

Tiny runs (+sweep=tiny: 4 seeds x 15 steps x 2 epochs) sharing the tests' compilation cache.
"""

import contextlib
import json
import os
import pathlib
import random
import re
import shutil
import signal
import stat
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

import acslwl_jax as ax
from acslwl_jax.output import aggregate, schema, store

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = ["+sweep=tiny"]
ENV = {**os.environ, "ACSLWL_CACHE_DIR": os.environ.get(
    "ACSLWL_TEST_CACHE", str(pathlib.Path.home() / ".cache" / "acslwl-jax-tests"))}

# Runs the CLI with a simulated file-system fault (root ignores permission bits, and no tmpfs can be
# mounted here): argv[1] = "rofs" (every new file under argv[2] fails with EROFS), "enospc"
# (shutil.disk_usage reports 4 KiB free) or "none"; the engine is replaced by a tripwire, so a
# message "COMPUTE STARTED" would show that the check came too late (with "none": a job that raises).
FAULTY = """
import errno, shutil, sys, tempfile
fault, target = sys.argv[1], sys.argv[2]
if fault == "rofs":
    real = tempfile.mkstemp
    def mkstemp(*a, dir=None, **k):
        if dir is not None and str(dir).startswith(target):
            raise OSError(errno.EROFS, "Read-only file system", str(dir))
        return real(*a, dir=dir, **k)
    tempfile.mkstemp = mkstemp
elif fault == "enospc":
    shutil.disk_usage = lambda p: shutil._ntuple_diskusage(10**12, 10**12 - 4096, 4096)
import acslwl_jax.engine.experiment as ex
def tripwire(*a, **k):
    raise RuntimeError("COMPUTE STARTED")
ex.run_phase2 = tripwire
sys.argv = ["acslwl-run"] + sys.argv[3:]
from acslwl_jax.cli import run
run()
"""


# Runs the CLI with the process held once phase1.json is in its staging directory (store.write_json
# sleeps after writing it), so that a kill lands between phase1.json and the commit: that window is
# otherwise the ~40 ms the remaining files take to write, which a poll can miss.
HOLD_AFTER_PHASE1 = """
import sys, time
from acslwl_jax.output import store
write_json = store.write_json
def held(obj, path, *args, **kwargs):
    write_json(obj, path, *args, **kwargs)
    if str(path).endswith("phase1.json"):
        time.sleep(600)
store.write_json = held
sys.argv = ["acslwl-run"] + sys.argv[1:]
from acslwl_jax.cli import run
run()
"""


def cli(*args, cwd=None, umask=0o022, **kw):
    return subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *args], capture_output=True, text=True,
                          timeout=600, cwd=cwd, env=ENV, umask=umask, **kw)


def popen(*args, cwd=None):
    return subprocess.Popen([sys.executable, "-m", "acslwl_jax.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=cwd, env=ENV, umask=0o022)


def one_line_error(proc, *needles):
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("acslwl-run: error: "), lines[0]
    for n in needles:
        assert n in lines[0], lines[0]
    assert "Traceback" not in proc.stderr and "COMPUTE STARTED" not in proc.stderr
    return lines[0]


def wait_for_lock(out: pathlib.Path, proc, timeout=120):
    """Until ``proc`` owns ``out`` (its staging directory exists)."""
    t0 = time.monotonic()
    while not list(out.glob(store.STAGING_PREFIX + "*")):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.05)


def mtimes(out):
    return {p.relative_to(out).as_posix(): p.stat().st_mtime_ns for p in out.rglob("*") if p.name != store.LOCK}


@pytest.fixture(scope="module")
def contested(tmp_path_factory):
    """Case 1: two runs on one directory at once; the first (32 seeds, figures) owns it."""
    work = tmp_path_factory.mktemp("contested")
    out = work / "X"
    first = popen(*TINY, "experiment.n_seeds=32", "output.figures=true", f"output.dir={out}", cwd=work)
    wait_for_lock(out, first)
    second = cli(*TINY, "experiment.n_seeds=64", f"output.dir={out}", cwd=work)
    stdout, stderr = first.communicate(timeout=600)
    assert first.returncode == 0, stderr[-3000:]
    return work, out, second, stdout + stderr


def test_concurrent_runs_exactly_one_finishes(contested):
    work, out, second, _ = contested
    one_line_error(second, f"{out} is in use by another run (pid", "output.wait=true")
    assert store.verify(out) == []
    assert json.loads((out / "summary.json").read_text())["n_seeds"] == 32
    assert len(pd.read_parquet(out / "seeds.parquet")) == 32 * 2
    assert sorted(p.name for p in (out / "figures").iterdir())  # the owner's figures, beside its tables
    assert not list(out.glob(store.STAGING_PREFIX + "*"))


def test_no_outputs_litter_modes_log_and_dictionary(contested):
    """Case 7 and the logging items: no ./outputs with output.dir, files 0644 under umask 022, the
    summary in acslwl-run.log, no 'Unable to initialize backend' line, the dictionary in the files."""
    work, out, _, stdout = contested
    assert not (work / "outputs").exists()
    for p in [out / "seeds.parquet", out / "DONE", out / "run.json", out / ".hydra" / "config.yaml",
              *sorted((out / "figures").iterdir())]:
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, p
    log = (out / "acslwl-run.log").read_text()
    assert "detection in epoch 0" in log and "detection in epoch 0" in stdout
    assert "Unable to initialize backend" not in log + stdout  # stdout + stderr of the run
    d = schema.read_dictionary(out / "seeds.parquet")
    assert d["__schema__"]["version"] == schema.SCHEMA_VERSION and d["bumps"]["unit"] == "count"
    assert set(d) - {"__schema__"} == set(pd.read_parquet(out / "seeds.parquet").columns)
    done = store.read_done(out)
    assert done["config"]["experiment"]["n_seeds"] == 32 and ".hydra/config.yaml" in done["files"]


def test_the_loading_example_of_docs_outputs_runs(contested):
    _, out, _, _ = contested
    text = (ROOT / "docs" / "outputs.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    code = code.replace('pathlib.Path("outputs/default/2026-01-05_10-00-00")', f"pathlib.Path({str(out)!r})")
    assert str(out) in code
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=ENV)
    assert proc.returncode == 0, proc.stderr
    assert f"b'{schema.SCHEMA_VERSION}'" in proc.stdout and "b'count'" in proc.stdout


def test_resume_checks_the_config_and_touches_nothing(contested):
    """Case 3: same config -> skipped; another t_max or seed -> exit 2 naming the keys."""
    work, out, _, _ = contested
    before = mtimes(out)
    same = cli(*TINY, "experiment.n_seeds=32", "output.figures=false", "experiment.chunk_size=32",
               f"output.dir={out}", cwd=work)
    assert same.returncode == 0 and "skipped" in same.stdout, same.stderr
    one_line_error(cli(*TINY, "experiment.n_seeds=32", "experiment.t_max=30", f"output.dir={out}", cwd=work),
                   "another configuration: experiment.t_max (finished: 15, now: 30)")
    one_line_error(cli(*TINY, "experiment.n_seeds=32", "experiment.seed=1", f"output.dir={out}", cwd=work),
                   "experiment.seed (finished: 0, now: 1)")
    assert mtimes(out) == before  # .hydra/*.yaml and the log included


def test_multirun_with_output_dir_gives_one_directory_per_job(tmp_path):
    """Case 2: output.dir in a multirun is the sweep's directory; each job has its own."""
    out = tmp_path / "S"
    proc = cli("-m", *TINY, f"output.dir={out}", "surprise.alpha=0.01,0.05",
               "hydra.callbacks.sweep.figures=false", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = sorted(p.parent.name for p in out.glob("*/DONE"))
    assert jobs == ["surprise.alpha=0.01", "surprise.alpha=0.05"]
    for j in jobs:
        assert store.verify(out / j) == []
        assert json.loads((out / j / "run.json").read_text())["config"]["surprise"]["alpha"] == float(j[-4:])
    df = pd.read_parquet(out / "aggregate.parquet")
    assert sorted(df["surprise.alpha"].unique()) == [0.01, 0.05]
    assert not (tmp_path / "multirun").exists() and not (tmp_path / "outputs").exists()
    # Resumed with another root seed: refused, naming the key (no silent mix of seeds).
    again = cli("-m", *TINY, f"output.dir={out}", "surprise.alpha=0.01,0.05", "experiment.seed=1",
                "hydra.callbacks.sweep.aggregate=false", cwd=tmp_path)
    assert again.returncode == 2 and "experiment.seed (finished: 0, now: 1)" in again.stderr


def test_sigkill_of_real_runs_never_leaves_a_false_done(tmp_path):
    """Real CLI runs killed at random moments after they own the directory (compute, writes,
    commit); then the next run succeeds. Case 4: a killed learned run's phase1.json never sits
    beside a later paper-prior run's DONE."""
    rng = random.Random(4)
    out = tmp_path / "K"
    learned = subprocess.Popen([sys.executable, "-c", HOLD_AFTER_PHASE1, *TINY, "agent.initial_ddn=learned",
                                "phase1.steps=2000", f"output.dir={out}"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=ENV, umask=0o022)
    t0 = time.monotonic()
    while not list(out.glob(store.STAGING_PREFIX + "*/phase1.json")):
        assert learned.poll() is None, learned.communicate()
        assert time.monotonic() - t0 < 300
        time.sleep(0.05)
    assert learned.poll() is None  # held after phase1.json, before the other files and the commit
    learned.send_signal(signal.SIGKILL)
    learned.wait(30)
    assert not (out / "DONE").exists() and not (out / "phase1.json").exists()
    for _ in range(3):
        p = popen(*TINY, f"output.dir={out}", cwd=tmp_path)
        wait_for_lock(out, p)
        time.sleep(rng.uniform(0.0, 3.0))
        p.send_signal(signal.SIGKILL)
        p.wait(30)
        if (out / "DONE").exists():  # finished before the kill: whole, then start over
            assert store.verify(out) == []
            (out / "DONE").unlink()
        assert not (out / "DONE").exists()
    final = cli(*TINY, f"output.dir={out}", cwd=tmp_path)
    assert final.returncode == 0, final.stderr[-3000:]
    assert store.verify(out) == []
    assert not (out / "phase1.json").exists() and not (out / "phase1_edges.parquet").exists()
    assert not list(out.glob(store.STAGING_PREFIX + "*")) and not list(out.glob(".*.tmp"))
    assert json.loads((out / "run.json").read_text())["config"]["agent"]["initial_ddn"] == "paper"


@pytest.mark.parametrize("fault", ["rofs", "enospc"])
def test_read_only_or_full_output_fails_before_compute(tmp_path, fault):
    """Case 5: a read-only or full output is one line, exit 2, before anything is computed, and
    nothing in the directory looks finished."""
    out = tmp_path / "ro"
    out.mkdir()
    proc = subprocess.run([sys.executable, "-c", FAULTY, fault, str(out), *TINY, f"output.dir={out}"],
                          capture_output=True, text=True, timeout=300, env=ENV, cwd=tmp_path)
    want = "Read-only file system" if fault == "rofs" else "4.0 KiB free, the run needs about"
    one_line_error(proc, f"output directory {out}", want)
    finished, unfinished = aggregate.find_jobs(tmp_path)
    assert finished == [] and unfinished == [] and not (out / "DONE").exists()


def test_a_job_that_raises_leaves_failed_and_the_aggregate_reports_it(tmp_path):
    out = tmp_path / "sweep" / "job"
    proc = subprocess.run([sys.executable, "-c", FAULTY, "none", str(out), *TINY, f"output.dir={out}"],
                          capture_output=True, text=True, timeout=300, env=ENV, cwd=tmp_path)
    assert proc.returncode == 1 and "COMPUTE STARTED" in proc.stderr
    failed = store.read_failed(out)
    assert failed["error"] == "RuntimeError" and failed["message"] == "COMPUTE STARTED"
    assert not (out / "DONE").exists() and not list(out.glob(store.STAGING_PREFIX + "*"))
    with pytest.raises(aggregate.AggregateError, match="1 failed job.*job: RuntimeError: COMPUTE STARTED"):
        aggregate.aggregate_directory(tmp_path / "sweep", figures=False)


BAD_INPUTS = [
    (["output.dir=/etc/passwd/x"], "cannot create the run directory /etc/passwd/x: Not a directory"),
    (["env.barrier_end=[4.5,1e5]"], "env.barrier_end=[4.5, 100000.0]: the fence must lie in the arena"),
    (["env.barrier_start=[4.5,-20.0]"], "env.barrier_start"),
    (["env.spike_gap=0.001"], "at most 1000"),
    (["experiment.n_seeds=1000000000"], "experiment.n_seeds=1000000000"),
    (["experiment.n_seeds=abc"], "invalid config value experiment.n_seeds='abc': must be an integer (got str)"),
    (["experiment.nseeds=4"], "Key 'nseeds' not in 'ExperimentConfig'"),
    (["experiment.n_seeds=[1,"], "no viable alternative at input"),
    (["+sweep=nope"], "Could not find 'sweep/nope'"),
]


@pytest.mark.parametrize(("args", "needle"), BAD_INPUTS, ids=[a[0] for a, _ in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, needle):
    """Case 6: geometry, memory, Hydra's type / unknown-key / grammar errors: one line, exit 2."""
    one_line_error(cli(*TINY, *args, cwd=tmp_path), needle)
    assert not (tmp_path / "outputs").exists() or not any((tmp_path / "outputs").rglob("DONE"))


CPT_PROBLEMS = {"object": "cpt_D holds an object array", "string": "cpt_HA must be a numeric array",
                "crc": "could not be read as .npz (BadZipFile: Bad CRC-32",
                "not_zip": "is not an .npz file (not a zip archive: it starts with b'0123')",
                "zip64_bomb": "cpt_D declares 8589934592 bytes"}


@pytest.mark.parametrize("problem", sorted(CPT_PROBLEMS))
def test_bad_cpt_file_is_one_line_and_exit_2(tmp_path, problem):
    """Issue 22, item 6 through the CLI: a 16-byte non-zip file says so; a small zip64 declaring a
    2 GiB array is refused from its headers (tests/test_cpt_file.py counts the bytes read)."""
    from test_cpt_file import npz_bomb

    from acslwl_jax.model import ddn

    arrays = {f"cpt_{n}": np.asarray(t[..., 0]) for n, t in zip(("D", "HA", "BT", "TVF"), ddn.paper_prior().cpts,
                                                                 strict=True)}
    path = tmp_path / "prior.npz"
    if problem == "object":
        arrays["cpt_D"] = np.array([{"a": 1}], dtype=object)
    elif problem == "string":
        arrays["cpt_HA"] = np.array(["0.5"])
    if problem == "not_zip":
        path.write_bytes(b"0123456789abcdef")
    elif problem == "zip64_bomb":
        npz_bomb(path, arrays)
    else:
        np.savez(path, **arrays)
    if problem == "crc":
        data = bytearray(path.read_bytes())
        data[200] ^= 0xFF
        path.write_bytes(bytes(data))
    out = tmp_path / "run"
    one_line_error(cli(*TINY, "agent.initial_ddn=file", f"agent.cpt_file={path}", f"output.dir={out}",
                       cwd=tmp_path), "agent.cpt_file", CPT_PROBLEMS[problem])
    assert not (out / "DONE").exists()


# ----------------------------------------------------------------------------------------------
# Issue 22: never touch what the run did not write; verify on every read; clean failures


def tree(root: pathlib.Path) -> dict:
    """Every entry under ``root`` with its bytes (a link: its target), to compare before and after."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        out[rel] = ("link", os.readlink(p)) if p.is_symlink() else p.read_bytes() if p.is_file() else "dir"
    return out


def test_a_users_directory_is_refused_before_anything_is_touched(tmp_path):
    """Issue 22, item 1, the reproducer: mkdir -p d/figures; acslwl-run output.dir=d
    agent.initial_ddn=file agent.cpt_file=/x.npz deleted d/figures (recovery ran before validation)."""
    d = tmp_path / "d"
    (d / "figures").mkdir(parents=True)
    (d / "figures" / "mine.png").write_bytes(b"the user's figure")
    (d / "notes.txt").write_text("the user's notes")
    before = tree(d)
    line = one_line_error(cli(f"output.dir={d}", "agent.initial_ddn=file", "agent.cpt_file=/x.npz", cwd=tmp_path),
                          f"{d} holds figures/, notes.txt, which this engine did not write")
    assert "nothing in it was changed" in line
    assert tree(d) == before  # not even a .lock was created


def test_a_planted_link_is_never_followed(tmp_path):
    """Issue 22, item 2: ln -s victim d/.lock; acslwl-run output.dir=d emptied the victim (the job
    log, a file Hydra writes into the run directory, is opened with O_NOFOLLOW too)."""
    victim = tmp_path / "victim"
    victim.write_text("precious")
    d = tmp_path / "d"
    d.mkdir()
    for name in (".lock", "acslwl-run.log"):
        (d / name).symlink_to(victim)
    one_line_error(cli(*TINY, f"output.dir={d}", cwd=tmp_path),
                   f"{d} holds .lock (a symbolic link), acslwl-run.log (a symbolic link), which this engine")
    assert victim.read_text() == "precious" and sorted(p.name for p in d.iterdir()) == [".lock", "acslwl-run.log"]


@pytest.fixture(scope="module")
def damaged(contested, tmp_path_factory):
    """Copies of the contested fixture's finished run, each damaged in one way after DONE."""
    _, out, _, _ = contested
    work = tmp_path_factory.mktemp("damaged")
    copies = {}
    for case in ("intact", "flipped", "edited", "deleted"):
        copy = work / "sweep" / case
        shutil.copytree(out, copy, symlinks=True)
        copies[case] = copy
    data = bytearray((copies["flipped"] / "seeds.parquet").read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit, the same size
    (copies["flipped"] / "seeds.parquet").write_bytes(bytes(data))
    run = (copies["edited"] / "run.json").read_text()
    assert '"alpha": 0.05' in run
    (copies["edited"] / "run.json").write_text(run.replace('"alpha": 0.05', '"alpha": 0.07'))  # a forged config
    (copies["deleted"] / "steps.parquet").unlink()
    return work, copies


def test_resume_refuses_a_damaged_directory_naming_the_file(damaged):
    """Issue 22, item 3: resume skipped a finished directory whatever its files held."""
    work, copies = damaged
    same = [*TINY, "experiment.n_seeds=32", "output.figures=true"]  # the finished job's configuration
    for case, needle in (("flipped", "seeds.parquet differs from the file DONE lists (SHA-256)"),
                         ("edited", "run.json differs from the file DONE lists (SHA-256)")):
        before = tree(copies[case])
        one_line_error(cli(*same, f"output.dir={copies[case]}", cwd=work), f"{copies[case]} is damaged: {needle}")
        assert tree(copies[case]) == before
    # a deleted file, and the intact copy skipped: tests/test_store.py (the same RunDirectory)


def test_every_read_path_verifies_the_manifest(damaged, capsys):
    """Issue 22, item 3: load_run, load_sweep, aggregate_sweep and acslwl-aggregate read a flipped
    byte or an edited run.json (a forged configuration entered the sweep table), and a deleted
    steps.parquet made load_run raise a TypeError."""
    from acslwl_jax import cli as cli_mod

    work, copies = damaged
    for case, needle in (("flipped", "seeds.parquet differs"), ("edited", "run.json differs"),
                         ("deleted", "steps.parquet is missing")):
        with pytest.raises(ax.RunError, match=f"is damaged: {needle}"):
            ax.load_run(copies[case])
        for read in (ax.load_sweep, ax.aggregate_sweep, aggregate.aggregate_directory):
            with pytest.raises(ax.AggregateError, match=f"{case} is damaged: {needle}"):
                read(copies[case])
        with pytest.raises(SystemExit) as err:
            cli_mod.aggregate([str(copies[case]), "--no-figures"])
        assert err.value.code == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("acslwl-aggregate: error: ") and needle in lines[0]
    # verify=False reads unchecked; a missing file is still one clean error naming it
    with pytest.raises(ax.RunError, match=r"holds DONE but lacks steps\.parquet"):
        ax.load_run(copies["deleted"], verify=False)
    assert ax.load_run(copies["edited"], verify=False).config.surprise.alpha == 0.07
    assert len(ax.load_run(copies["intact"]).seeds) == 32 * 2
    cli_mod.aggregate([str(copies["edited"]), "--no-figures", "--no-verify"])
    assert "1 finished job(s)" in capsys.readouterr().out


def test_names_with_dot_dot_stay_inside_their_directories(tmp_path):
    """Issue 22, item 4: experiment.name=a/../../b wrote ./b/; an override value with ../ in a sweep
    put a job directory (and its .lock) outside the sweep directory."""
    work = tmp_path / "w" / "x"
    work.mkdir(parents=True)
    one_line_error(cli(*TINY, "experiment.name=a/../../b", cwd=work), "experiment.name='a/../../b'",
                   "must be a plain directory name")
    one_line_error(cli("-m", *TINY, "experiment.name=a/../../b", "surprise.alpha=0.01,0.05", cwd=work),
                   "experiment.name='a/../../b'")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["w", "x"]
    # A swept value with ../ (agent.cpt_file is read only with initial_ddn=file): the job directory is
    # one escaped name inside the sweep; the memory check then stops the job before it computes.
    sweep = work / "sweep"
    escape = "../../../escape/a"
    proc = cli("-m", *TINY, f"hydra.sweep.dir={sweep}", f"agent.cpt_file={escape},{escape}2",
               "experiment.n_seeds=1000000000", cwd=work)
    one_line_error(proc, "experiment.n_seeds=1000000000")
    assert [p.name for p in sweep.iterdir() if p.is_dir()] == \
        ["agent.cpt_file=..%2F..%2F..%2Fescape%2Fa,experiment.n_seeds=1000000000"]
    assert not (tmp_path / "w" / "escape").exists() and not (tmp_path / "escape").exists()
    # Hydra's own subdir would resolve outside: the job refuses before it writes anything there.
    proc = cli("-m", *TINY, f"hydra.sweep.dir={sweep}2", f"agent.cpt_file={escape},{escape}2",
               "hydra.sweep.subdir=${hydra.job.override_dirname}", cwd=work)
    one_line_error(proc, "is outside the sweep directory", "refusing to write there")
    outside = list(tmp_path.rglob("escape"))
    assert all(not any(d.rglob("*.lock")) and not any(d.rglob(".lock")) for d in outside)


# Runs the CLI with ENOSPC raised from inside the job once it owns its directory (as a write of the
# computation would raise it on a disk that filled meanwhile); the computation itself is left out.
FULL_DISK = """
import errno, os, sys
import acslwl_jax.api as api
target = sys.argv[1]
def _run(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device", os.path.join(target, "seeds.parquet"))
api._run = _run
sys.argv = ["acslwl-run"] + sys.argv[2:]
from acslwl_jax.cli import run
run()
"""


def test_a_disk_that_fills_during_the_run_is_one_line(tmp_path):
    """Issue 22, item 5: ENOSPC while writing gave a traceback and exit 1; now one line, exit 2,
    nothing that looks finished (no DONE, no staging directory), FAILED with reason io."""
    out = tmp_path / "full"
    proc = subprocess.run([sys.executable, "-c", FULL_DISK, str(out), *TINY, f"output.dir={out}"],
                          capture_output=True, text=True, timeout=600, env=ENV, cwd=tmp_path)
    one_line_error(proc, f"the run in {out} failed: No space left on device (ENOSPC): {out}/seeds.parquet",
                   "nothing was committed")
    assert sorted(p.name for p in out.iterdir()) == [".lock", "FAILED"]
    assert store.read_failed(out)["reason"] == "io"


def test_a_real_full_tmpfs_is_one_line(tmp_path):
    """Issue 22, item 5 on a real file system (root only): a 4 MiB tmpfs, filled once the run owns its
    directory; the streamed path (experiment.chunk_size) writes through pyarrow."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    fs = tmp_path / "fs"
    fs.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(fs)], capture_output=True).returncode:
        pytest.skip("no tmpfs can be mounted here")
    try:
        out = fs / "run"
        proc = popen(*TINY, "experiment.chunk_size=2", f"output.dir={out}", cwd=tmp_path)
        wait_for_lock(out, proc)
        time.sleep(1.0)  # past the free-space check, before the first chunk is written
        with contextlib.suppress(OSError), open(fs / "filler", "wb") as fh:
            while True:
                fh.write(bytes(1 << 16))
        stdout, stderr = proc.communicate(timeout=600)
        one_line_error(subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr),
                       f"the run in {out} failed: No space left on device (ENOSPC)")
        assert not (out / "DONE").exists() and not list(out.glob(store.STAGING_PREFIX + "*"))
    finally:
        subprocess.run(["umount", str(fs)], check=False)


def _interrupt(out: pathlib.Path, sig: int, cwd: pathlib.Path) -> subprocess.CompletedProcess:
    """A run without the compilation cache (so it compiles for a while), sent ``sig`` 2 s after it
    owns its directory."""
    env = {**ENV, "ACSLWL_CACHE_DIR": "off"}
    proc = subprocess.Popen([sys.executable, "-m", "acslwl_jax.cli", *TINY, f"output.dir={out}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd, env=env)
    wait_for_lock(out, proc)
    time.sleep(2.0)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=120)  # a hang guard, not a timing assertion
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def test_sigint_and_sigterm_during_compile_stop_with_failed(tmp_path):
    """Issue 22, item 10: Ctrl-C during compile took ~30 s, printed a JAX traceback and died with
    SIGSEGV (or was swallowed by an XLA callback and the run went on); now the run stops at once,
    FAILED says interrupted, one line, exit 130 (SIGINT) / 143 (SIGTERM), and the next run recovers."""
    out = tmp_path / "run"
    for sig, code in ((signal.SIGINT, 130), (signal.SIGTERM, 143)):
        proc = _interrupt(out, sig, tmp_path)
        assert proc.returncode == code, proc.stderr[-3000:]
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert lines == [f"acslwl-run: interrupted by {signal.Signals(sig).name}: {out} marked FAILED (reason: "
                         "interrupted), nothing committed; run the same command again to start over"], proc.stderr
        failed = store.read_failed(out)
        assert failed["reason"] == "interrupted" and failed["message"] == f"interrupted by {signal.Signals(sig).name}"
        assert sorted(p.name for p in out.iterdir()) == [".lock", "FAILED"]
    again = cli(*TINY, f"output.dir={out}", cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert store.verify(out) == [] and store.read_failed(out) is None


def test_stray_and_duplicate_jobs_are_reported_not_counted(tmp_path, capsys):
    """Issue 22, item 8: the aggregate double-counted a stray job directory that multirun.yaml does
    not list, and two jobs with the same configuration (a sweep run again into a new timestamp)."""
    from omegaconf import OmegaConf
    from test_aggregate import _cfg, make_job

    from acslwl_jax import cli as cli_mod

    study = tmp_path / "study"
    for stamp, values in (("t1", "1,2"), ("t2", "1")):
        sweep = study / stamp
        cfg = _cfg(sweep, task=[f"x.a={values}"])
        cfg.hydra.sweep.subdir = "${acslwl_dirname:${hydra.job.override_dirname}}"
        sweep.mkdir(parents=True)
        OmegaConf.save(cfg, sweep / "multirun.yaml")
        for v in values.split(","):
            make_job(sweep / f"x.a={v}", overrides=[f"x.a={v}"])
    make_job(study / "t1" / "x.a=3", overrides=["x.a=3"])  # finished, but not a job of t1's sweep
    cli_mod.aggregate([str(study), "--no-figures"])
    captured = capsys.readouterr()
    df = pd.read_parquet(study / "aggregate.parquet")
    assert sorted(df.job.unique()) == ["t1/x.a=1", "t1/x.a=2"]
    assert "1 stray director(ies) not counted" in captured.err and "t1/x.a=3" in captured.err
    assert "t2/x.a=1 (= t1/x.a=1)" in captured.err
    assert "t1/x.a=3" in captured.out and "same configuration as t1/x.a=1" in captured.out
    sweep = ax.load_sweep(study)
    assert sorted(sweep.job.unique()) == ["t1/x.a=1", "t1/x.a=2"] and sweep.attrs["stray"] == ["t1/x.a=3"]
    assert sweep.attrs["duplicates"] == [{"job": "t2/x.a=1", "same_as": "t1/x.a=1"}]


def test_output_dir_and_another_sweep_dir_are_refused(tmp_path):
    proc = cli("-m", *TINY, f"output.dir={tmp_path / 'a'}", f"hydra.sweep.dir={tmp_path / 'b'}",
               "surprise.alpha=0.01,0.05", cwd=tmp_path)
    one_line_error(proc, "output.dir is the sweep's directory", "set only one of them")
    assert not (tmp_path / "a").exists() or not any((tmp_path / "a").rglob("DONE"))
