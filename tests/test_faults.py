"""Fault injection through the real CLI (issue 13): concurrent runs on one directory, SIGKILL,
a full or read-only output, resume with a changed config, a multirun with output.dir, file modes,
and every bad input of the issue as one line with exit status 2 before anything is computed.

Tiny runs (+sweep=tiny: 4 seeds x 15 steps x 2 epochs) sharing the tests' compilation cache.
"""

import json
import os
import pathlib
import random
import re
import signal
import stat
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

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
    assert "b'1'" in proc.stdout and "b'count'" in proc.stdout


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
    learned = popen(*TINY, "agent.initial_ddn=learned", "phase1.steps=2000", f"output.dir={out}", cwd=tmp_path)
    t0 = time.monotonic()
    while not list(out.glob(store.STAGING_PREFIX + "*/phase1.json")):
        assert learned.poll() is None, learned.communicate()
        assert time.monotonic() - t0 < 300
        time.sleep(0.05)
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
    (["experiment.n_seeds=abc"], "Value 'abc' of type 'str' could not be converted to Integer"),
    (["experiment.nseeds=4"], "Key 'nseeds' not in 'ExperimentConfig'"),
    (["experiment.n_seeds=[1,"], "no viable alternative at input"),
    (["+sweep=nope"], "Could not find 'sweep/nope'"),
]


@pytest.mark.parametrize(("args", "needle"), BAD_INPUTS, ids=[a[0] for a, _ in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, needle):
    """Case 6: geometry, memory, Hydra's type / unknown-key / grammar errors: one line, exit 2."""
    one_line_error(cli(*TINY, *args, cwd=tmp_path), needle)
    assert not (tmp_path / "outputs").exists() or not any((tmp_path / "outputs").rglob("DONE"))


@pytest.mark.parametrize("problem", ["object", "string", "crc"])
def test_bad_cpt_file_is_one_line_and_exit_2(tmp_path, problem):
    from acslwl_jax.model import ddn

    arrays = {f"cpt_{n}": np.asarray(t[..., 0]) for n, t in zip(("D", "HA", "BT", "TVF"), ddn.paper_prior().cpts,
                                                                 strict=True)}
    path = tmp_path / "prior.npz"
    if problem == "object":
        arrays["cpt_D"] = np.array([{"a": 1}], dtype=object)
    elif problem == "string":
        arrays["cpt_HA"] = np.array(["0.5"])
    np.savez(path, **arrays)
    if problem == "crc":
        data = bytearray(path.read_bytes())
        data[200] ^= 0xFF
        path.write_bytes(bytes(data))
    out = tmp_path / "run"
    one_line_error(cli(*TINY, "agent.initial_ddn=file", f"agent.cpt_file={path}", f"output.dir={out}",
                       cwd=tmp_path), "agent.cpt_file")
    assert not (out / "DONE").exists()


def test_output_dir_and_another_sweep_dir_are_refused(tmp_path):
    proc = cli("-m", *TINY, f"output.dir={tmp_path / 'a'}", f"hydra.sweep.dir={tmp_path / 'b'}",
               "surprise.alpha=0.01,0.05", cwd=tmp_path)
    one_line_error(proc, "output.dir is the sweep's directory", "set only one of them")
    assert not (tmp_path / "a").exists() or not any((tmp_path / "a").rglob("DONE"))
