"""The design-space search (``acslwl-search``, acslwl_jax/search.py and study.py; issues #15, #22, #25).

Objectives of claim records; the study files; bad input (one line, exit 2, nothing written); tiny
studies end to end (8 seeds, 10 steps, 2 epochs, a space of agent.p and em.kappa, which change no
static shape, so every trial after the first reuses the compiled programs): 2 trials and a resumed
third (a repeated configuration answered from its run), a second invocation refused while one runs,
a killed study resumed with its RUNNING trial marked FAIL, a multi-objective (NSGA-II) Pareto front,
two worker processes, and a trial directory that already exists.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest
import yaml

from acslwl_jax import search, study
from acslwl_jax.output import objective

optuna = pytest.importorskip("optuna")
ROOT = pathlib.Path(__file__).resolve().parents[1]
S = optuna.trial.TrialState
BASE = ["experiment.t_max=10", "experiment.max_epochs=2", "em.max_iters=3", "output.trace_seeds=0",
        "output.progress=false", "surprise.calibration_seeds=32"]


# ----------------------------------------------------------------------------------------------
# Objectives


def _claims(verdicts, lo=0.6, hi=0.7):
    return [{"id": i, "verdict": v, "statistic": 0.0, "lo": lo, "hi": hi, "n": 10}
            for i, v in enumerate(verdicts)]


def test_objective_counts_holding_claims_first_then_margins():
    five = _claims(["holds"] * 5 + ["fails"] * 3)
    four = _claims(["holds"] * 4 + ["fails"] * 4, lo=0.99, hi=-5.0)  # better margins, fewer holds
    assert 5 <= objective.objective(five) < 6 and 4 <= objective.objective(four) < 5
    assert objective.objective(five) > objective.objective(four)
    near = _claims(["holds"] * 4 + ["fails"] * 4, lo=0.49, hi=0.51)
    far = _claims(["holds"] * 4 + ["fails"] * 4, lo=0.01, hi=0.99)
    assert objective.objective(near) > objective.objective(far)  # the tie-break


def test_claim_margins_follow_each_verdict_rule():
    assert objective.claim_margin({"id": 0, "verdict": "holds", "lo": 0.0, "hi": 0.05}) == pytest.approx(0.5)
    assert objective.claim_margin({"id": 0, "verdict": "fails", "lo": 0.4, "hi": 0.45}) == -1.0
    assert objective.claim_margin({"id": 4, "verdict": "holds", "lo": 0.3, "hi": 0.4}) == pytest.approx(0.5)
    assert objective.claim_margin({"id": 2, "verdict": "fails", "lo": 0.3, "hi": 0.4}) == pytest.approx(-0.4)
    assert objective.claim_margin({"id": 6, "verdict": "holds", "lo": -9.0, "hi": -2.0}) > 0.9
    assert objective.claim_margin({"id": 5, "verdict": "undetermined", "lo": None, "hi": None}) == -1.0
    assert objective.objective([]) == pytest.approx(0.0)


def _record(cid, verdict, statistic=None, lo=None, hi=None):
    return {"id": cid, "name": "", "verdict": verdict, "statistic": statistic, "lo": lo, "hi": hi, "n": 64,
            "measure": "", "after": "final"}


def test_named_objectives_of_claim_records():
    claims = [_record(0, "fails", 0.4, 0.3, 0.5), _record(1, "holds", 0.9, 0.8, 0.95),
              _record(6, "holds", -2.0, -3.0, -1.5), _record(7, "holds", 0.8, 0.7, 0.9)]
    assert objective.claims_held(claims) == 3.0
    assert objective.false_detection(claims) == pytest.approx(0.4)
    # both hold: min(tanh(1.5), 2 (0.7 - 0.5)) = 0.4 > 0
    assert objective.detour_margin(claims) == pytest.approx(min(float(__import__("math").tanh(1.5)), 0.4))
    # claim 7 fails by its lower bound: the margin is negative, the smaller one
    fails7 = claims[:3] + [_record(7, "fails", 0.4, 0.3, 0.5)]
    assert objective.detour_margin(fails7) == pytest.approx(-0.4)
    # claim 6 fails (its fence part) although its bump interval is below 0: not positive
    fails6 = [claims[0], _record(6, "fails", -2.0, -3.0, -1.5), claims[3]]
    assert objective.detour_margin(fails6) == 0.0
    # no control run, undetermined claims: the worst values, finite
    none = [_record(0, "undetermined"), _record(6, "undetermined"), _record(7, "undetermined")]
    assert objective.false_detection(none) == 1.0 and objective.detour_margin(none) == -1.0
    assert objective.values(list(objective.OBJECTIVES), []) == [0.0, -1.0, 1.0, 0.0]
    assert {k: o.direction for k, o in objective.OBJECTIVES.items()} == {
        "claims_held": "maximize", "detour_margin": "maximize", "false_detection": "minimize",
        "objective": "maximize"}


# ----------------------------------------------------------------------------------------------
# Study files and bad input


FIRST_SPACE = ("agent.p", "agent.l_left", "agent.l_straight", "agent.l_right", "agent.c_straight", "agent.c_aside",
               "agent.d_up", "utility.depth", "utility.heading", "utility.tvf", "utility.bump",
               "utility.energy_scale", "surprise.test", "surprise.alpha", "surprise.detect_threshold",
               "surprise.calibration", "em.data", "em.kappa")


@pytest.mark.parametrize("name", sorted(p.stem for p in study.CONF.glob("*.yaml")))
def test_every_study_file_is_valid_with_the_first_search_space(name, tmp_path):
    defn, base = search._prepare([f"search={name}"], cwd=tmp_path, check_dirs=False)
    assert set(FIRST_SPACE) <= set(defn.space) and defn.seeds >= 512 and defn.n_trials >= 24
    assert defn.dir == tmp_path / "multirun" / defn.name and defn.storage == defn.dir / "journal.log"
    for key, dist in study.distributions(defn).items():
        assert dist.__class__.__name__.endswith("Distribution"), key
    for point in defn.enqueue:
        study.trial_config(defn, base, defn.points[point])
    if name == "detour":  # issue #25's search: NSGA-II over the final-model claims
        assert defn.sampler["name"] == "nsga2" and defn.sampler["seed"] is not None
        assert defn.objectives == {"claims_held": "maximize", "detour_margin": "maximize",
                                   "false_detection": "minimize"}
        assert defn.space["em.kappa"].get("log") is True
    assert not (tmp_path / "multirun").exists()


def _yaml(tmp_path, **changes) -> pathlib.Path:
    data = {"name": "tiny", "dir": str(tmp_path / "study"), "n_trials": 2, "seeds": 8,
            "sampler": {"name": "tpe", "seed": 7, "n_startup_trials": 10},
            "objectives": {"claims_held": "maximize", "detour_margin": "maximize", "false_detection": "minimize"},
            "overrides": BASE,
            "space": {"agent.p": {"type": "float", "low": 0.1, "high": 0.9},
                      "em.kappa": {"type": "float", "low": 0.1, "high": 10.0, "log": True}}}
    data.update(changes)
    path = tmp_path / f"{data['name']}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


BAD = [
    (["search.n_trail=3"], "search.n_trail", "unknown key"),
    (["search.n_trials=0"], "search.n_trials", "integer >= 1"),
    (["search.space.agent.p={type:float,low:0.5,high:0.1}"], "search.space.agent.p.high", "must be >= low"),
    (["search.space.agent.p={type:beta}"], "search.space.agent.p.type", "float, int, categorical"),
    (["search.space.em.kappa={type:float,low:0.0,high:1.0,log:true}"], "search.space.em.kappa.low", "log"),
    (["search.space.agent.p={type:float,low:0.1,high:1.5}"], "search.space.agent.p", "agent.p=1.5"),
    (["search.space.agent.q={type:float,low:0.0,high:1.0}"], "search.space.agent.q", "unknown configuration key"),
    (["search.space.surprise.test={type:categorical,choices:[per_step,bogus]}"], "search.space.surprise.test",
     "bogus"),
    (["search.sampler.population_size=4"], "search.sampler.population_size", "only for sampler nsga2"),
    (["search.objectives.false_detection=maximize"], "search.objectives.false_detection", "must be minimize"),
    (["search.objectives={accuracy:maximize}"], "search.objectives.accuracy", "unknown objective"),
    (["search.workers=0"], "search.workers", "integer in [1, 64]"),
    (["agent.p=0.3"], "agent.p", "searched by the study"),
    (["experiment.n_seeds=4"], "experiment.n_seeds", "search.seeds"),
    (["experiment.t_max=0"], "experiment.t_max", "integer"),
    (["search.enqueue=[nowhere]"], "search.enqueue", "not a point"),
]


@pytest.mark.parametrize("args,field,text", BAD, ids=[b[1] for b in BAD])
def test_bad_input_is_one_line_naming_the_field_exit_2_before_anything_runs(args, field, text, tmp_path, capsys,
                                                                               monkeypatch):
    from acslwl_jax import api

    def never(*a, **k):  # pragma: no cover - reached only when validation lets a bad value through
        raise AssertionError("a trial ran")

    monkeypatch.setattr(api, "run_directory", never)
    with pytest.raises(SystemExit) as exc:
        search.main([f"search={_yaml(tmp_path)}", *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("acslwl-search: error:"), err
    assert field in err and text in err, err
    assert not (tmp_path / "study").exists()


def test_unwritable_storage_directory_is_one_line_naming_the_field(tmp_path, capsys):
    (tmp_path / "file").write_text("not a directory")
    with pytest.raises(SystemExit) as exc:
        search.main([f"search={_yaml(tmp_path)}", f"search.storage={tmp_path / 'file' / 'sub' / 'journal.log'}"])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and "search.storage" in err, err
    assert not list((tmp_path / "study").glob("journal.log*"))


def test_the_old_sweep_command_fails_with_one_line_pointing_to_acslwl_search(tmp_path):
    from acslwl_jax import api
    from acslwl_jax.config import ConfigError

    proc = subprocess.run([sys.executable, "-m", "acslwl_jax.cli", "-m", "+sweep=[detour_search,tiny]"],
                          cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "acslwl-search" in lines[0] and "+sweep=detour_search" in lines[0], lines
    assert not (tmp_path / "multirun").exists()
    with pytest.raises(ConfigError, match="acslwl-search"):
        api.compose(["+sweep=detour_search"])


# ----------------------------------------------------------------------------------------------
# Tiny studies


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("JAX_COMPILATION_CACHE_DIR",
                   env.get("ACSLWL_TEST_CACHE", str(pathlib.Path.home() / ".cache" / "acslwl-jax-tests")))
    env.pop("HYDRA_FULL_ERROR", None)
    return env


def _trials(tmp_path):
    return study.load_study(tmp_path / "study").get_trials(deepcopy=False)


def _finished(trials):
    return [t for t in trials if t.state == S.COMPLETE and "duplicate_of" not in t.user_attrs]


def test_search_runs_two_trials_then_resumes_for_a_third_without_rerunning_a_repeat(tmp_path, capsys):
    import pandas as pd

    import acslwl_jax as ax

    path = _yaml(tmp_path)
    assert search.main([f"search={path}"]) == 0
    out = capsys.readouterr().out
    assert "trial 1 of 2 finished" in out and "trial 2 of 2 finished" in out and "ETA" in out, out
    trials = _trials(tmp_path)
    assert [t.state for t in trials] == [S.COMPLETE, S.COMPLETE]
    root = tmp_path / "study"
    for t in trials:  # each trial ran in its own run directory, its values are its summary's objectives
        run = root / t.user_attrs["run_dir"]
        assert t.user_attrs["run_dir"] == f"trials/{t.number:05d}" and (run / "DONE").is_file()
        done = json.loads((run / "DONE").read_text())
        assert done["config_hash"] == t.user_attrs["config_hash"]
        summary = json.loads((run / "summary.json").read_text())
        assert t.values == objective.values(["claims_held", "detour_margin", "false_detection"], summary["claims"])
        info = json.loads((run / "run.json").read_text())
        assert info["config"]["agent"]["p"] == t.params["agent.p"] and info["config"]["experiment"]["n_seeds"] == 8
        assert t.user_attrs["pid"] == os.getpid() and t.user_attrs["host"]
    results = pd.read_csv(root / "results.csv")
    assert list(results.trial) == [0, 1] and set(results.run_dir) == {"trials/00000", "trials/00001"}
    assert {"claims_held", "detour_margin", "false_detection", "agent.p", "em.kappa", "claim0_verdict"} <= set(
        results.columns)
    assert ax.load_study(root).study_name == "tiny"
    swept = ax.load_sweep(root)  # the study directory reads as a sweep, one job per trial
    assert set(swept.job) == set(results.run_dir)
    stamps = {p: p.stat().st_mtime_ns for p in root.glob("trials/*/DONE")}

    # Resume to 3 trials, with trial 1's exact point enqueued first: it is answered from trial 1's
    # run (not run again), then one new configuration runs.
    again = [f"search.points.again.{k}={v!r}" for k, v in trials[1].params.items()]
    assert search.main([f"search={path}", "search.n_trials=3", *again, "search.enqueue=[again]"]) == 0
    out = capsys.readouterr().out
    assert "repeats the configuration of trial 1" in out and "trial 3 of 3 finished" in out, out
    trials = _trials(tmp_path)
    repeat = [t for t in trials if "duplicate_of" in t.user_attrs]
    assert len(repeat) == 1 and repeat[0].user_attrs["duplicate_of"] == 1 and repeat[0].values == trials[1].values
    assert repeat[0].user_attrs["run_dir"] == "trials/00001"
    done = _finished(trials)
    assert len(done) == 3 and len({t.user_attrs["config_hash"] for t in done}) == 3
    assert [t.params for t in trials[:2]] == [trials[0].params, trials[1].params]
    assert sorted(p.name for p in (root / "trials").iterdir()) == sorted(
        t.user_attrs["run_dir"].split("/")[1] for t in done)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps  # the finished trials were not touched
    assert search.main([f"search={path}", "search.n_trials=3"]) == 0  # done: nothing runs
    assert "nothing to run" in capsys.readouterr().out and len(_trials(tmp_path)) == len(trials)


def _start(tmp_path, *args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "acslwl_jax.search", f"search={_yaml(tmp_path)}", *args],
                            cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(check, proc: subprocess.Popen, timeout: float = 600.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = check()
        if value:
            return value
        if proc.poll() is not None:
            raise AssertionError(f"the first invocation ended ({proc.returncode}): {proc.stderr.read()[-2000:]}")
        time.sleep(0.2)
    raise AssertionError("timed out")


def _running_trial(tmp_path):
    journal = tmp_path / "study" / "journal.log"
    if not journal.is_file():
        return None
    try:
        return next((t for t in _trials(tmp_path) if t.state == S.RUNNING and "overrides" in t.user_attrs), None)
    except (KeyError, ValueError):  # the study is being created
        return None


def test_a_second_invocation_on_a_running_study_is_refused_in_one_line(tmp_path, capsys):
    first = _start(tmp_path, "search.n_trials=100")
    try:
        lock = search.lock_path(tmp_path / "study" / "journal.log")

        def locked():
            return lock.is_file() and f'"pid": {first.pid}' in lock.read_text()

        _wait_for(locked, first)
        n_before = len(_trials(tmp_path)) if (tmp_path / "study" / "journal.log").is_file() else 0
        assert search.main([f"search={_yaml(tmp_path)}", "search.n_trials=100"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "in use by another acslwl-search" in err, err
        assert f"pid {first.pid}" in err
        if n_before:
            assert len(_trials(tmp_path)) >= n_before  # the refused invocation added nothing of its own
        assert all(t.user_attrs.get("pid") == first.pid for t in _trials(tmp_path))
        # SIGTERM stops the first one: exit 143, its trial in hand marked FAIL, nothing left RUNNING.
        _wait_for(lambda: _running_trial(tmp_path), first)
        first.send_signal(signal.SIGTERM)
        assert first.wait(timeout=300) == 143
        states = [t.state for t in _trials(tmp_path)]
        assert S.RUNNING not in states and S.FAIL in states
        failed = [t for t in _trials(tmp_path) if t.state == S.FAIL]
        assert all(t.user_attrs.get("error") == "interrupted" for t in failed)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()


def test_a_killed_study_is_resumed_and_its_running_trial_marked_failed(tmp_path, capsys):
    first = _start(tmp_path, "search.n_trials=100")
    try:
        _wait_for(lambda: _running_trial(tmp_path), first)
        time.sleep(0.5)  # into the run (a kill in the middle of a journal write: test_a_torn_journal_...)
        first.send_signal(signal.SIGKILL)
        first.wait()
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    stale = [t for t in _trials(tmp_path) if t.state == S.RUNNING]
    assert len(stale) == 1 and stale[0].user_attrs["pid"] == first.pid
    n_done = len(_finished(_trials(tmp_path)))
    assert search.main([f"search={_yaml(tmp_path)}", f"search.n_trials={n_done + 1}"]) == 0
    out = capsys.readouterr().out
    assert f"trial {stale[0].number} was left RUNNING by pid {first.pid}" in out and "marked FAIL" in out, out
    trials = _trials(tmp_path)
    t = trials[stale[0].number]
    assert t.state == S.FAIL and f"pid {first.pid}" in t.user_attrs["error"]
    assert (tmp_path / "study" / t.user_attrs["run_dir"] / "FAILED").is_file()
    assert S.RUNNING not in [x.state for x in trials] and len(_finished(trials)) == n_done + 1


def test_a_multi_objective_study_has_a_pareto_front(tmp_path, capsys):
    import pandas as pd

    path = _yaml(tmp_path, n_trials=3, sampler={"name": "nsga2", "seed": 3, "population_size": 2})
    assert search.main([f"search={path}"]) == 0
    assert "Pareto front" in capsys.readouterr().out
    st = study.load_study(tmp_path / "study")
    assert [d.name for d in st.directions] == ["MAXIMIZE", "MAXIMIZE", "MINIMIZE"]
    done = [t for t in st.trials if t.state == S.COMPLETE]
    assert len(done) == 3
    sign = (1.0, 1.0, -1.0)  # as maximisation

    def dominates(a, b):
        x = [s * v for s, v in zip(sign, a.values, strict=True)]
        y = [s * v for s, v in zip(sign, b.values, strict=True)]
        return all(p >= q for p, q in zip(x, y, strict=True)) and x != y

    front = {t.number for t in done if not any(dominates(o, t) for o in done)}
    assert front and {t.number for t in st.best_trials} == front
    pareto = pd.read_csv(tmp_path / "study" / "pareto.csv")
    assert set(pareto.trial) == front
    assert list(pareto.columns[:5]) == ["trial", "state", "claims_held", "detour_margin", "false_detection"]


def test_two_workers_run_distinct_trials_in_their_own_directories(tmp_path, monkeypatch, capsys):
    for key, value in _env().items():
        monkeypatch.setenv(key, value)
    path = _yaml(tmp_path, n_trials=3, sampler={"name": "random", "seed": 5})
    assert search.main([f"search={path}", "--workers", "2"]) == 0
    trials = _trials(tmp_path)
    done = _finished(trials)
    assert len(done) == 3 and all(t.state == S.COMPLETE for t in trials)  # no overshoot, nothing failed
    # which worker asks first is timing; each worker is its own process
    by_worker = {}
    for t in trials:
        by_worker.setdefault(t.user_attrs["worker"], set()).add(t.user_attrs["pid"])
    assert set(by_worker) <= {0, 1} and all(len(p) == 1 for p in by_worker.values())
    if 0 in by_worker:
        assert by_worker[0] == {os.getpid()}  # worker 0 is the invocation itself
    assert len(set().union(*by_worker.values())) == len(by_worker)
    dirs = [t.user_attrs["run_dir"] for t in done]
    assert len(set(dirs)) == 3 and all((tmp_path / "study" / d / "DONE").is_file() for d in dirs)


def test_a_trial_directory_that_exists_is_never_written_into(tmp_path, capsys):
    mine = tmp_path / "study" / "trials" / "00000"
    mine.mkdir(parents=True)
    (mine / "notes.txt").write_text("someone else's")
    assert search.main([f"search={_yaml(tmp_path)}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "exists already" in err and str(mine) in err, err
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    t = _trials(tmp_path)[0]
    assert t.state == S.FAIL and "exists already" in t.user_attrs["error"]


def test_a_torn_journal_write_and_a_stale_journal_lock_are_repaired(tmp_path):
    """What a writer killed in the middle of a journal write leaves: Optuna's symlink lock and a last
    record without its newline. Without the repair the next record appended is glued to the torn one
    and lost (Optuna raises on the append), and every later writer waits out Optuna's 30 s grace."""
    journal = tmp_path / "journal.log"
    st = optuna.create_study(study_name="s", storage=study.journal_storage(journal))
    st.enqueue_trial({"x": 1.0})
    whole = journal.read_bytes()
    with open(journal, "ab") as fh:
        fh.write(b'{"op_code": 4, "worker_id": "torn')
    lock = tmp_path / "journal.log.lock"
    os.symlink(journal, lock)
    os.utime(lock, (time.time() - 60, time.time() - 60), follow_symlinks=False)
    notes = study.repair_journal(journal)
    assert len(notes) == 2 and not os.path.lexists(lock) and journal.read_bytes() == whole
    st = optuna.load_study(study_name="s", storage=study.journal_storage(journal))
    st.enqueue_trial({"x": 2.0})  # appends again, and reads back
    assert [t.state for t in optuna.load_study(study_name="s", storage=study.journal_storage(journal)).trials] == [
        S.WAITING, S.WAITING]
    assert study.repair_journal(journal) == []  # a sound journal is left alone


def test_a_running_trial_whose_run_finished_is_completed_from_its_run_directory(tmp_path, capsys):
    """Killed between the run's commit (DONE) and Optuna's tell: the next invocation completes the
    trial from the run directory's summary instead of failing it."""
    import shutil

    path = _yaml(tmp_path, n_trials=1)
    assert search.main([f"search={path}"]) == 0
    st = study.load_study(tmp_path / "study")
    first = st.trials[0]
    dead = subprocess.Popen(["true"])
    dead.wait()  # a pid that has ended
    trial = st.ask(study.distributions(study.load_definition(str(path))))
    for key, value in (("host", first.user_attrs["host"]), ("pid", dead.pid),
                       ("config_hash", first.user_attrs["config_hash"]), ("run_dir", f"trials/{trial.number:05d}")):
        trial.set_user_attr(key, value)
    shutil.copytree(tmp_path / "study" / first.user_attrs["run_dir"], tmp_path / "study" / f"trials/{trial.number:05d}")
    capsys.readouterr()
    assert search.main([f"search={path}", "search.n_trials=1"]) == 0
    assert f"trial {trial.number} was left RUNNING by pid {dead.pid}" in capsys.readouterr().out
    t = study.load_study(tmp_path / "study").trials[trial.number]
    assert t.state == S.COMPLETE and t.values == first.values and t.user_attrs["recovered"] is True


def test_a_key_the_engine_gained_at_its_default_does_not_block_a_resume():
    """A study created before a key existed resumes when the key sits at its default (which is the
    behaviour before it); a changed value of an old key, or a new key off its default, blocks it."""
    from acslwl_jax import search

    new = {"em.refit_every": 0, "env.patch": False, "agent.p": 0.2}
    assert search._base_changes({"agent.p": 0.2}, new) == []
    assert search._base_changes({"agent.p": 0.3}, new) == ["agent.p"]
    assert search._base_changes({"agent.p": 0.2}, {**new, "em.refit_every": 25}) == ["em.refit_every"]
    assert search._base_changes({"agent.p": 0.2, "em.refit_every": 25}, new) == ["em.refit_every"]
