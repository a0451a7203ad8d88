"""The run-directory protocol (output/store.py): one owner, staged files, checked resume, recovery.

Fault injection without JAX: a subprocess runs the save path (``RunDirectory`` + the real writers)
with a fake result, so SIGKILL can hit any moment of it cheaply; tests/test_faults.py does the same
through the real CLI.
"""

import json
import os
import pathlib
import random
import signal
import stat
import subprocess
import sys
import textwrap
import time

import pandas as pd
import pytest

from acslwl_jax.output import store

CONFIG = {"experiment": {"n_seeds": 4, "t_max": 15, "seed": 0, "chunk_size": 0},
          "surprise": {"alpha": 0.05, "detect_threshold": None}, "output": {"dir": "x", "figures": False}}

# A fake job: lock, write several files slowly into the staging directory, commit. argv: dir, tag,
# seconds to sleep between files, wait flag.
FAKE_JOB = textwrap.dedent("""
    import sys, time, pathlib
    import pandas as pd
    from acslwl_jax.output import store
    out, tag, pause, wait = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4] == "1"
    config = {"experiment": {"n_seeds": int(tag), "t_max": 15}, "output": {"dir": out}}
    try:
        with store.RunDirectory(out, config, wait=wait) as rd:
            if rd.finished:
                print("skipped"); sys.exit(0)
            print("locked", flush=True)
            n = int(tag)
            for name in ("seeds", "steps"):
                store.write_parquet(pd.DataFrame({"seed": range(n), "tag": [n] * n}), rd.staging / f"{name}.parquet")
                time.sleep(pause)
            store.write_json({"n_seeds": n}, rd.staging / "summary.json")
            (rd.staging / "figures").mkdir()
            store.atomic_write_bytes(rd.staging / "figures" / "a.png", b"png" * n)
            time.sleep(pause)
            store.write_json({"config": config}, rd.staging / "run.json")
            rd.commit()
    except store.RunDirError as err:
        print(f"acslwl-run: error: {err}", file=sys.stderr); sys.exit(2)
    print("done")
""")


def fake_job(out, tag, pause=0.0, wait=False, **kw):
    return subprocess.Popen([sys.executable, "-c", FAKE_JOB, str(out), str(tag), str(pause), "1" if wait else "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def consistent(out: pathlib.Path) -> None:
    """A finished directory holds one job's files: the manifest matches and every table agrees."""
    assert store.verify(out) == []
    n = json.loads((out / "summary.json").read_text())["n_seeds"]
    for name in ("seeds", "steps"):
        assert set(pd.read_parquet(out / f"{name}.parquet").tag) == {n}
    assert (out / "figures" / "a.png").read_bytes() == b"png" * n
    assert store.read_done(out)["config"]["experiment"]["n_seeds"] == n
    assert not list(out.glob(store.STAGING_PREFIX + "*"))


def test_commit_writes_done_last_with_a_manifest(tmp_path):
    out = tmp_path / "run"
    with store.RunDirectory(out, CONFIG) as rd:
        assert not rd.finished and rd.staging.parent == out
        store.write_json({"a": 1}, rd.staging / "summary.json")
        assert not (out / "summary.json").exists() and not (out / "DONE").exists()
        rd.commit()
    done = store.read_done(out)
    assert set(done["files"]) == {"summary.json"}
    assert done["config_hash"] == store.config_hash(CONFIG)
    assert store.verify(out) == []
    assert json.loads((out / store.OWNED).read_text())["entries"] == ["summary.json"]  # named before moved
    good = (out / "summary.json").read_bytes()
    (out / "summary.json").write_text("{}")
    assert store.verify(out) == ["summary.json has 2 bytes, DONE lists 12"]  # sizes first
    flipped = bytearray(good)
    flipped[3] ^= 1  # the same size, one bit changed
    (out / "summary.json").write_bytes(bytes(flipped))
    assert store.verify(out) == ["summary.json differs from the file DONE lists (SHA-256)"]


def test_resume_skips_the_same_config_and_touches_nothing(tmp_path):
    out = tmp_path / "run"
    with store.RunDirectory(out, CONFIG) as rd:
        store.write_json({"a": 1}, rd.staging / "summary.json")
        rd.commit()
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name != store.LOCK}
    other_output = {**CONFIG, "output": {"dir": "elsewhere", "figures": True},
                    "experiment": {**CONFIG["experiment"], "chunk_size": 32}}
    with store.RunDirectory(out, other_output) as rd:
        assert rd.finished and rd.staging is None
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name != store.LOCK} == before


def test_resume_with_another_config_names_the_keys(tmp_path):
    out = tmp_path / "run"
    with store.RunDirectory(out, CONFIG) as rd:
        rd.commit()
    changed = {**CONFIG, "experiment": {**CONFIG["experiment"], "t_max": 30, "seed": 1}}
    with pytest.raises(store.ConfigMismatch) as info:
        with store.RunDirectory(out, changed):
            pass
    assert info.value.keys == ["experiment.seed", "experiment.t_max"]
    msg = str(info.value)
    assert "experiment.t_max (finished: 15, now: 30)" in msg and "\n" not in msg


def test_null_and_a_value_differ_in_the_hash():
    a = {"surprise": {"detect_threshold": None}}
    b = {"surprise": {"detect_threshold": 0.975}}
    assert store.config_hash(a) != store.config_hash(b)
    assert store.config_diff(a, b) == ["surprise.detect_threshold"]
    assert store.config_hash({"output": {"dir": "a"}, "x": {"y": 1}}) == store.config_hash({"x": {"y": 1}})


def test_an_older_done_is_checked_against_run_json(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "DONE").write_text(json.dumps({"finished": 1.0}))  # the format before the manifest
    store.write_json({"config": CONFIG}, out / "run.json")
    with store.RunDirectory(out, CONFIG) as rd:
        assert rd.finished
    changed = {**CONFIG, "surprise": {"alpha": 0.01, "detect_threshold": None}}
    with pytest.raises(store.ConfigMismatch, match=r"surprise.alpha \(finished: 0.05, now: 0.01\)"):
        with store.RunDirectory(out, changed):
            pass


def test_overwrite_replaces_a_finished_directory_whole(tmp_path):
    out = tmp_path / "run"
    with store.RunDirectory(out, CONFIG) as rd:
        store.write_json({"a": 1}, rd.staging / "summary.json")
        store.write_json({"old": True}, rd.staging / "phase1.json")
        rd.commit()
    changed = {**CONFIG, "surprise": {"alpha": 0.01, "detect_threshold": None}}
    with store.RunDirectory(out, changed, overwrite=True) as rd:
        assert not rd.finished and not (out / "DONE").exists() and not (out / "phase1.json").exists()
        store.write_json({"a": 2}, rd.staging / "summary.json")
        rd.commit()
    assert store.verify(out) == [] and store.read_done(out)["config_hash"] == store.config_hash(changed)
    assert json.loads((out / "summary.json").read_text()) == {"a": 2}


def test_save_directory_in_one_call(tmp_path):
    out = tmp_path / "run"
    record = store.save_directory(out, CONFIG, lambda d: store.write_json({"a": 1}, d / "summary.json"))
    assert set(record["files"]) == {"summary.json"} and store.verify(out) == []
    with pytest.raises(store.RunDirError, match="refusing to overwrite"):
        store.save_directory(out, CONFIG, lambda d: None)
    store.save_directory(out, CONFIG, lambda d: store.write_json({"a": 2}, d / "summary.json"), overwrite=True)
    assert json.loads((out / "summary.json").read_text()) == {"a": 2}


def test_resume_false_refuses_a_finished_directory(tmp_path):
    out = tmp_path / "run"
    with store.RunDirectory(out, CONFIG) as rd:
        rd.commit()
    with pytest.raises(store.RunDirError, match="refusing to overwrite"):
        with store.RunDirectory(out, CONFIG, resume=False):
            pass


def test_a_raising_job_leaves_failed_and_no_done(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(ZeroDivisionError):
        with store.RunDirectory(out, CONFIG) as rd:
            store.write_json({"a": 1}, rd.staging / "summary.json")
            1 / 0  # noqa: B018
    assert not (out / "DONE").exists() and not (out / "summary.json").exists()
    failed = store.read_failed(out)
    assert failed["error"] == "ZeroDivisionError" and "division by zero" in failed["message"]
    assert not list(out.glob(store.STAGING_PREFIX + "*"))
    with store.RunDirectory(out, CONFIG) as rd:  # the next attempt removes the marker
        assert not (out / "FAILED").exists()
        rd.commit()


def test_leftovers_of_a_killed_job_are_cleaned_under_the_lock(tmp_path):
    """Case 4 of issue 13: a killed job's files never sit beside a later DONE. What the engine can
    prove it wrote is removed: staging directories, its temporary files, the entries its ownership
    record (or an older version's commit journal) names, its FAILED marker."""
    out = tmp_path / "run"
    out.mkdir()
    (out / ".staging-99999").mkdir()  # a dead process's staging directory
    (out / ".staging-99999" / "seeds.parquet").write_text("x")
    (out / ".DONE.abcd1234.tmp").write_text("x")  # an atomic write of DONE cut short
    (out / ".owned").write_text(json.dumps({"format": 1, "entries": ["phase1.json", "figures"]}))
    (out / "phase1.json").write_text("{}")  # moved in by a commit that was killed before DONE
    (out / "figures").mkdir()
    (out / "figures" / "a.png").write_text("x")
    (out / ".commit").write_text(json.dumps(["claims.json"]))  # an older version's journal
    (out / "claims.json").write_text("{}")
    store.mark_failed(out, RuntimeError("earlier attempt"))
    with store.RunDirectory(out, CONFIG) as rd:
        store.write_json({"a": 1}, rd.staging / "summary.json")
        rd.commit()
    names = sorted(p.name for p in out.iterdir())
    assert names == [".lock", ".owned", "DONE", "summary.json"]
    assert store.verify(out) == []


@pytest.mark.parametrize("plant", ["user_figures", "unnamed_result", "user_notes", "lock_with_content"])
def test_a_directory_with_foreign_entries_is_refused_untouched(tmp_path, plant):
    """Issue 22, item 1: entries no record of the engine names (a user's figures/, a result file of
    an unknown writer) make the directory foreign: refused with one line, nothing changed."""
    out = tmp_path / "run"
    out.mkdir()
    (out / ".staging-99999").mkdir()  # the engine's own leftovers are not removed either
    if plant == "user_figures":
        (out / "figures").mkdir()
        (out / "figures" / "mine.png").write_text("the user's figure")
    elif plant == "unnamed_result":
        (out / "seeds.parquet").write_text("not named by any record of the engine")
    elif plant == "user_notes":
        (out / "FAILED").write_text("not JSON: not the engine's marker")
    else:
        (out / ".lock").write_text("the user's own file called .lock")
    before = {p.relative_to(out).as_posix(): p.read_bytes() if p.is_file() else None for p in out.rglob("*")}
    with pytest.raises(store.ForeignEntries) as err:
        with store.RunDirectory(out, CONFIG):
            pass
    msg = str(err.value)
    assert "\n" not in msg and "which this engine did not write" in msg
    assert {"user_figures": "figures/", "unnamed_result": "seeds.parquet", "user_notes": "FAILED",
            "lock_with_content": ".lock"}[plant] in msg
    after = {p.relative_to(out).as_posix(): p.read_bytes() if p.is_file() else None for p in out.rglob("*")}
    assert after == before


def test_planted_links_are_never_followed(tmp_path):
    """Issue 22, item 2: a symbolic link (or a hard link) named .lock is refused without opening the
    target for writing; a link in place of a result file is replaced, never written through."""
    victim = tmp_path / "victim"
    victim.write_text("precious")
    for kind in ("symlink", "hardlink"):
        out = tmp_path / kind
        out.mkdir()
        (out / ".lock").symlink_to(victim) if kind == "symlink" else os.link(victim, out / ".lock")
        with pytest.raises(store.ForeignEntries, match=r"holds \.lock \(a (symbolic link|file with other hard links)"):
            with store.RunDirectory(out, CONFIG):
                pass
        assert victim.read_text() == "precious"
    out = tmp_path / "run"
    with store.RunDirectory(out, CONFIG) as rd:
        (rd.staging / "summary.json").symlink_to(victim)  # planted inside the staging directory
        with pytest.raises(FileExistsError):
            store.create_file(rd.staging / "summary.json")
        store.write_json({"a": 1}, rd.staging / "summary.json")  # atomic: replaces the link
        rd.commit()
    assert victim.read_text() == "precious" and not (out / "summary.json").is_symlink()


def test_overwrite_and_a_removed_done_keep_proving_ownership(tmp_path):
    """After DONE is removed by hand (or by an overwrite killed half-way), .owned still names the
    job's files: the next run removes them and only them."""
    out = tmp_path / "run"
    with store.RunDirectory(out, CONFIG) as rd:
        store.write_json({"a": 1}, rd.staging / "summary.json")
        store.write_json({"b": 1}, rd.staging / "phase1.json")
        rd.commit()
    (out / "DONE").unlink()
    (out / "acslwl-run.log").write_text("the log Hydra appends to")
    with store.RunDirectory(out, CONFIG, edge_files=["acslwl-run.log"]) as rd:
        assert sorted(p.name for p in out.iterdir()) == [".lock", store.STAGING_PREFIX + str(os.getpid()),
                                                         "acslwl-run.log"]
        store.write_json({"a": 2}, rd.staging / "summary.json")
        rd.commit()
    assert (out / "acslwl-run.log").read_text() == "the log Hydra appends to"
    (out / "notes.txt").write_text("added by the user beside a finished run")
    with store.RunDirectory(out, CONFIG) as rd:  # resume: nothing is touched, the user's file may stay
        assert rd.finished
    with pytest.raises(store.ForeignEntries, match="notes.txt"):  # overwrite would remove files: refused
        with store.RunDirectory(out, CONFIG, overwrite=True):
            pass
    assert store.verify(out) == [] and (out / "notes.txt").exists()


def test_resume_verifies_the_manifest(tmp_path):
    """Issue 22, item 3: a finished directory is skipped only when its files match DONE."""
    out = tmp_path / "run"
    with store.RunDirectory(out, CONFIG) as rd:
        store.write_json({"config": CONFIG, "n": 12345}, rd.staging / "run.json")
        rd.commit()
    text = (out / "run.json").read_text()
    (out / "run.json").write_text(text.replace("12345", "54321"))  # an edited run.json, same size
    with pytest.raises(store.Damaged, match=r"run\.json differs from the file DONE lists \(SHA-256\)"):
        with store.RunDirectory(out, CONFIG):
            pass
    (out / "run.json").unlink()
    with pytest.raises(store.Damaged, match=r"run\.json is missing"):
        with store.RunDirectory(out, CONFIG):
            pass
    done = json.loads((out / "DONE").read_text())
    done["config"]["experiment"]["n_seeds"] = 5  # a forged configuration in DONE itself
    (out / "DONE").write_text(json.dumps(done))
    assert "DONE's configuration does not match its configuration hash (DONE was edited)" in store.verify(out)


def test_abort_from_another_thread_marks_failed(tmp_path):
    """What a SIGINT watcher does (cli._Interrupts): the owner is given up at once, FAILED says why,
    a later commit fails, and the next run recovers the directory."""
    out = tmp_path / "run"
    with store.RunDirectory(out, CONFIG) as rd:
        store.write_json({"a": 1}, rd.staging / "summary.json")
        assert store.abort_active("interrupted by SIGINT") == [out]
        with pytest.raises(store.RunDirError, match="nothing staged"):
            rd.commit()
    failed = store.read_failed(out)
    assert failed["reason"] == "interrupted" and failed["message"] == "interrupted by SIGINT"
    assert not (out / "DONE").exists() and not list(out.glob(store.STAGING_PREFIX + "*"))
    assert store.abort_active("again") == []
    with store.RunDirectory(out, CONFIG) as rd:
        rd.commit()
    assert store.read_failed(out) is None and store.verify(out) == []


def test_path_component_cannot_leave_its_directory():
    for text in ("agent.cpt_file=../../x.npz", "a=/etc", "..", ".", "a%2Fb", "x=1,y=a/b"):
        name = store.path_component(text)
        assert "/" not in name and name not in (".", "..")
        from urllib.parse import unquote

        assert unquote(name) == text
    assert store.path_component("surprise.alpha=0.01,surprise.test=pooled") == \
        "surprise.alpha=0.01,surprise.test=pooled"
    assert store.path_component("") == ""


def test_second_owner_fails_at_once_or_waits(tmp_path):
    out = tmp_path / "run"
    with store.RunDirectory(out, CONFIG):
        with pytest.raises(store.RunDirBusy, match=f"pid {os.getpid()}.*output.wait=true"):
            with store.RunDirectory(out, CONFIG):
                pass
    p = fake_job(out, 3, pause=0.3)
    assert p.stdout.readline().strip() == "locked"
    t0 = time.monotonic()
    waiter = fake_job(out, 3, wait=True)
    assert waiter.wait(60) == 0 and p.wait(60) == 0
    assert time.monotonic() - t0 > 0.3  # it queued behind the owner, then found the job finished
    assert "skipped" in waiter.stdout.read()
    consistent(out)


def test_concurrent_jobs_exactly_one_finishes(tmp_path):
    out = tmp_path / "run"
    a = fake_job(out, 32, pause=2.0)  # long enough for b to start on a loaded machine
    assert a.stdout.readline().strip() == "locked"
    b = fake_job(out, 64)
    _, err_b = b.communicate(timeout=60)
    assert b.returncode == 2
    assert err_b.strip().count("\n") == 0 and "is in use by another run" in err_b
    assert a.wait(60) == 0
    consistent(out)
    assert json.loads((out / "summary.json").read_text())["n_seeds"] == 32


def test_sigkill_at_random_moments_never_leaves_a_false_done(tmp_path):
    """20 fake jobs killed at random moments (before the lock, while writing, while committing):
    never a DONE beside inconsistent files; the next run finishes."""
    rng = random.Random(13)
    out = tmp_path / "run"
    outcomes = {"done": 0, "unfinished": 0}
    for i in range(20):
        if (out / "DONE").exists():
            (out / "DONE").unlink()  # start over: the next job must clean and rewrite everything
        p = fake_job(out, rng.choice([3, 5, 8]), pause=0.02)
        if i % 4 and p.stdout.readline().strip() == "locked":
            time.sleep(rng.uniform(0.0, 0.15))  # inside the writes and the commit
        else:
            time.sleep(rng.uniform(0.0, 0.5))  # during start-up, before or at the lock
        p.send_signal(signal.SIGKILL)
        p.wait(30)
        if (out / "DONE").exists():
            outcomes["done"] += 1
            consistent(out)
        else:
            outcomes["unfinished"] += 1
            assert store.verify(out) == []
    assert outcomes["unfinished"] > 0  # the kills did hit running jobs
    if (out / "DONE").exists():
        (out / "DONE").unlink()
    last = fake_job(out, 5)
    assert last.wait(60) == 0, last.stderr.read()
    consistent(out)
    assert sorted(p.name for p in out.iterdir()) == [".lock", ".owned", "DONE", "figures", "run.json",
                                                     "seeds.parquet", "steps.parquet", "summary.json"]


def test_files_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        out = tmp_path / "run"
        with store.RunDirectory(out, CONFIG) as rd:
            store.write_parquet(pd.DataFrame({"a": [1]}), rd.staging / "seeds.parquet")
            (rd.staging / "figures").mkdir()
            store.atomic_write_bytes(rd.staging / "figures" / "f.png", b"x")
            rd.commit()
        for p in [out / "seeds.parquet", out / "DONE", out / store.LOCK, out / "figures" / "f.png"]:
            assert stat.S_IMODE(p.stat().st_mode) == 0o644, p
        assert stat.S_IMODE((out / "figures").stat().st_mode) == 0o755
    finally:
        os.umask(old)


def test_unwritable_directories_fail_in_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(store.RunDirError, match=r"is not writable: Not a directory"):
        store.check_writable(blocker / "x")
    if os.geteuid() == 0:
        pytest.skip("root ignores directory permissions")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(store.RunDirError, match="Permission denied"):
            with store.RunDirectory(ro / "run", CONFIG):
                pass
    finally:
        ro.chmod(0o755)


def test_free_space_check(tmp_path, monkeypatch):
    import shutil

    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(100, 100 - 10, 10))
    with pytest.raises(store.RunDirError, match="has 10 B free, the run needs about 1.0 KiB"):
        store.check_free_space(tmp_path, 1024)
