"""``acslwl-search``: the design-space search, an Optuna study driving :func:`acslwl_jax.api.run_directory`.

::

    acslwl-search                                          # conf/search/detour.yaml
    acslwl-search search=detour search.n_trials=8 search.workers=2 +variant=detour_tpe em.max_iters=50
    acslwl-search search=my_study.yaml --show              # the resolved study, nothing run

Arguments are Hydra-style overrides: ``search=NAME`` selects the study (``conf/search/NAME.yaml`` or a
``.yaml`` path), ``search.KEY=VALUE`` changes it (:mod:`acslwl_jax.study`), every other override
configures the base of every trial exactly as on ``acslwl-run`` (Hydra's compose API on the embedded
``conf/``, group selections such as ``+variant=NAME`` included).

What one invocation does, in this order:

1. Validates the study, the base configuration and every bound of the space: a bad value is one
   line naming the key, exit status 2, before the storage is touched or anything is compiled.
2. Takes the study lock, ``<storage>.search-lock`` (``flock``, opened with ``O_NOFOLLOW``): a second
   invocation on the same storage is refused with one line, exit status 2 (not queued). Worker
   processes share the lock's open file, so it is held until the last of them ends.
3. Opens (or creates) the study in its ``JournalStorage`` and checks that its objectives and its
   base configuration are the ones it was created with.
4. Recovers what a killed invocation left: Optuna's journal lock of a killed writer and a torn last
   record (:func:`acslwl_jax.study.repair_journal`); a trial still ``RUNNING`` (none can be
   running: the lock was free) is completed from its run directory when that holds ``DONE`` with the trial's
   configuration hash, and otherwise marked ``FAIL`` (user attribute ``error`` names the host and
   pid recorded when it started).
5. Enqueues the study's ``enqueue`` points that have no trial yet.
6. Runs trials in ``search.workers`` processes until ``search.n_trials`` distinct configurations
   have finished (a resumed study continues to that total). Each trial: ask (under a second lock,
   ``<storage>.ask-lock``, so that workers never overshoot), configure, and then either answer from
   an earlier trial of the same configuration (same configuration hash: not run again, its values
   reused, user attribute ``duplicate_of``; not counted) or create ``<dir>/trials/<number>/`` with an
   exclusive ``mkdir`` and run it there through the run-directory protocol (whole or absent,
   ``DONE`` last), then tell the objectives.
7. Writes ``results.parquet``, ``results.csv`` and ``pareto.csv`` in the study directory.

One line per trial on stdout (``trial k of N ...; ETA ...``); errors on stderr. Exit status: 0 done,
1 ``search.max_failed`` trials failed, 2 bad input / study in use / a trial directory that exists,
130 / 143 interrupted (SIGINT / SIGTERM; the running trial is marked FAIL).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence

from acslwl_jax.config import ConfigError, config_to_dict

PROG = "acslwl-search"
#: Consecutive proposals of already finished configurations after which a worker stops (the space
#: is exhausted, e.g. a small categorical space).
MAX_REPEATS = 50


class SearchError(RuntimeError):
    """A refusal or failure of the search as a whole; ``code`` is the exit status."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


class Terminated(BaseException):
    """SIGINT or SIGTERM (``signum``), raised in the main thread so that the trial in hand is marked
    FAIL. The handler raises it at once and also records the signal, and the trial loop checks the
    record after every jitted epoch call (the run's progress callback) and before every trial: an
    exception raised inside a callback that Python ignores (a garbage-collector callback of JAX, for
    one) is raised again there."""

    def __init__(self, signum: int = signal.SIGTERM):
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = int(signum)


_STOP: dict = {"signum": None}


def _on_signal(signum, frame):  # pragma: no cover - exercised through the CLI
    import gc

    _STOP["signum"] = signum
    # Python ignores (and prints) an exception raised in a garbage-collector callback: leave it to
    # the next check of _STOP then.
    if frame is not None and any(getattr(cb, "__code__", None) is frame.f_code for cb in gc.callbacks):
        return
    raise Terminated(signum)


def _check_stop() -> None:
    if _STOP["signum"] is not None:
        raise Terminated(_STOP["signum"])


def _say(text: str) -> None:
    print(f"{PROG}: {text}", flush=True)


def _fail(message: str, code: int = 2):
    print(f"{PROG}: error: {message}", file=sys.stderr, flush=True)
    sys.exit(code)


# ----------------------------------------------------------------------------------------------
# Locks


def _open_lock(path: pathlib.Path) -> int:
    from acslwl_jax.output import store

    try:
        return os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, store.file_mode())
    except OSError as err:
        raise SearchError(f"cannot open the lock file {path}: {err.strerror}") from None


def lock_path(storage: pathlib.Path) -> pathlib.Path:
    """The study lock of a journal file: ``<storage>.search-lock``."""
    return storage.with_name(storage.name + ".search-lock")


def acquire_study_lock(storage: pathlib.Path) -> int:
    """Take the study lock (non-blocking); returns its file descriptor (held until closed in every
    process that shares it).

    Raises:
      SearchError: another invocation holds it (the message names its pid, host and start).
    """
    path = lock_path(storage)
    fd = _open_lock(path)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        owner = ""
        with contextlib.suppress(OSError, ValueError):
            info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
            owner = f" (pid {info.get('pid')} on {info.get('host')}, since {info.get('since')})"
        os.close(fd)
        if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise SearchError(f"the study {storage} is in use by another {PROG}{owner}; wait for it to finish "
                              "(one invocation at a time per study; its workers: search.workers)") from None
        raise SearchError(f"cannot lock {path}: {err.strerror}") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                              "since": time.strftime("%Y-%m-%dT%H:%M:%S")}).encode(), 0)
    return fd


@contextlib.contextmanager
def _ask_lock(storage: pathlib.Path):
    fd = _open_lock(storage.with_name(storage.name + ".ask-lock"))
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------------------------
# Setting up


def _prepare(args: Sequence[str], cwd: os.PathLike | None = None, check_dirs: bool = True):
    """Definition and composed base (a nested dict), validated; with ``check_dirs`` the study directory
    and the storage's are created and proven writable. Raises ConfigError."""
    from omegaconf import OmegaConf

    from acslwl_jax import api, study
    from acslwl_jax.output import store

    selection, search_ovs, base_ovs = study.split_overrides(args)
    defn = study.load_definition(selection, search_ovs, base_ovs, cwd=cwd)
    base = OmegaConf.to_container(api.compose(list(defn.overrides)), resolve=True)
    base.pop("hydra", None)
    study.check_space(defn, base)
    dirs = (("search.dir", defn.dir), ("search.storage", defn.storage.parent)) if check_dirs else ()
    for key, path in dirs:
        try:
            store.check_writable(path)
        except store.RunDirError as err:
            raise ConfigError(key, str(path), str(err)) from None
    return defn, base


def _host_pid_alive(host, pid) -> bool:
    """True when ``pid`` on ``host`` is a live ``acslwl-search`` process of this machine (a safeguard:
    under the study lock no other invocation's trial can be running)."""
    if host != socket.gethostname() or not isinstance(pid, int) or pid == os.getpid():
        return False
    try:
        cmd = pathlib.Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    return b"acslwl-search" in cmd or b"acslwl_jax.search" in cmd


def _open_study(defn, base: dict, n_existing_hint: int = 0, worker: int = 0, create: bool = False):
    import optuna

    from acslwl_jax import study as study_lib

    storage = study_lib.journal_storage(defn.storage)
    exists = defn.name in optuna.get_all_study_names(storage)
    if not exists and not create:  # pragma: no cover - the parent creates it before the workers start
        raise SearchError(f"no study {defn.name} in {defn.storage}")
    if not exists:
        st = optuna.create_study(study_name=defn.name, storage=storage, directions=defn.directions)
        st.set_user_attr("objectives", defn.objective_names)
        st.set_user_attr("base_config", _base_view(defn, base))
        st.set_user_attr("created", time.strftime("%Y-%m-%dT%H:%M:%S"))
    else:
        st = optuna.load_study(study_name=defn.name, storage=storage)
        old = st.user_attrs.get("objectives")
        if old is not None and list(old) != defn.objective_names:
            raise ConfigError("search.objectives", defn.objective_names,
                              f"the study {defn.name} in {defn.storage} was created with {list(old)}; keep them, "
                              "or start another study (search.name, search.dir)")
        old_base = st.user_attrs.get("base_config")
        if isinstance(old_base, dict):
            keys = _base_changes(old_base, _base_view(defn, base))
            if keys:
                a, b = old_base, _base_view(defn, base)
                shown = ", ".join(f"{k} (study: {a.get(k, '<unset>')}, now: {b.get(k, '<unset>')})" for k in keys[:4])
                raise ConfigError("overrides", list(defn.overrides),
                                  f"the study {defn.name} was created with another base configuration: {shown}; "
                                  "use its overrides and search.seeds, or start another study (search.name)")
    n_existing = len(st.get_trials(deepcopy=False)) if create else n_existing_hint
    st.sampler = study_lib.make_sampler(defn, n_existing, worker)
    if create:
        st.set_user_attr("definition", defn.as_dict())  # the latest invocation's, for the dashboard
    return st, n_existing


def _base_view(defn, base: dict) -> dict:
    """The trials' shared configuration (flat, hashed keys) without the searched keys."""
    from acslwl_jax import study as study_lib
    from acslwl_jax.output import store

    flat = store.hashed_config(config_to_dict(study_lib.trial_config(defn, base, {})))
    return store._jsonable({k: v for k, v in flat.items() if k not in defn.space})


def _base_changes(old: dict, new: dict) -> list[str]:
    """The keys in which a study's recorded base configuration ``old`` and today's ``new`` differ,
    except a key the engine gained after the study was created (absent from ``old``) that ``new``
    holds at its default: new keys default to the behaviour before them (bit for bit, tested per
    key), so the study's earlier trials ran that configuration."""
    from acslwl_jax.config import load_config
    from acslwl_jax.output import store

    defaults = store._jsonable(store.hashed_config(config_to_dict(load_config())))
    return [k for k in store.config_diff(old, new)
            if not (k not in old and k in defaults and new.get(k) == defaults[k])]


def _run_dir_values(defn, attrs: dict):
    """The objectives of a trial's finished run directory (DONE with the trial's configuration hash
    and an intact manifest), or None."""
    from acslwl_jax.output import objective, store

    rel = attrs.get("run_dir")
    if not rel or "duplicate_of" in attrs:
        return None
    path = defn.dir / rel
    done = store.read_done(path)
    if not done or done.get("config_hash") != attrs.get("config_hash") or store.verify(path):
        return None
    try:
        summary = json.loads((path / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return objective.values(defn.objective_names, summary.get("claims") or []), summary


def _set_attr(st, trial, key: str, value) -> None:
    """A user attribute of a trial this process did not ask (a FrozenTrial): Optuna has no public
    setter for it, so through the study's storage."""
    st._storage.set_trial_user_attr(trial._trial_id, key, value)


def recover(st, defn) -> list[str]:
    """Trials left RUNNING by a killed invocation (call under the study lock): completed from their
    run directory when it finished, else marked FAIL. Returns one text per trial."""
    import optuna

    from acslwl_jax.output import store

    notes = []
    for t in st.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        host, pid = t.user_attrs.get("host"), t.user_attrs.get("pid")
        if _host_pid_alive(host, pid):
            raise SearchError(f"trial {t.number} of {defn.name} is RUNNING in the live process {pid} on {host}, "
                              "which does not hold the study lock; stop it first")
        found = _run_dir_values(defn, t.user_attrs)
        if found is not None:
            values, summary = found
            _set_attr(st, t, "recovered", True)
            _set_attr(st, t, "claims", _verdicts(summary))
            st.tell(t.number, values)
            notes.append(f"trial {t.number} was left RUNNING by pid {pid} on {host}, but its run directory "
                         f"finished: completed from {t.user_attrs.get('run_dir')}/summary.json")
            continue
        reason = f"stale: left RUNNING by pid {pid} on {host}, which ended (a killed {PROG})"
        _set_attr(st, t, "error", reason)
        st.tell(t.number, state=optuna.trial.TrialState.FAIL)
        rel = t.user_attrs.get("run_dir")
        if rel and (defn.dir / rel).is_dir() and store.read_done(defn.dir / rel) is None:
            store.mark_failed(defn.dir / rel, RuntimeError(reason))
        notes.append(f"trial {t.number} was left RUNNING by pid {pid} on {host} (process ended): marked FAIL")
    return notes


def enqueue_points(st, defn) -> list[str]:
    """Enqueue each ``enqueue`` point without a COMPLETE, RUNNING or WAITING trial."""
    import optuna

    S = optuna.trial.TrialState
    live = {t.user_attrs.get("point") for t in st.get_trials(deepcopy=False)
            if t.state in (S.COMPLETE, S.RUNNING, S.WAITING)}
    added = []
    for name in defn.enqueue:
        if name not in live:
            st.enqueue_trial(defn.points[name], user_attrs={"point": name})
            added.append(name)
    return added


def _verdicts(summary: dict) -> dict:
    return {str(c["id"]): c["verdict"] for c in summary.get("claims") or []}


def _finished(trials) -> int:
    import optuna

    return sum(1 for t in trials if t.state == optuna.trial.TrialState.COMPLETE and "duplicate_of" not in t.user_attrs)


# ----------------------------------------------------------------------------------------------
# The trial loop (one worker)


def _fmt_s(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.1f} h"


def _value_text(defn, values) -> str:
    return ", ".join(f"{n}={v:.4g}" for n, v in zip(defn.objective_names, values, strict=True))


def run_worker(defn, base: dict, st, worker: int = 0) -> dict:
    """Run trials until the study holds ``n_trials`` distinct finished configurations.

    Returns:
      counts of this worker: ``run``, ``repeated``, ``failed``, and ``exhausted`` (True when it
      stopped after :data:`MAX_REPEATS` repeated configurations in a row).

    Raises:
      SearchError: ``max_failed`` trials failed (code 1); a trial directory exists or cannot be used
        (code 2).
      KeyboardInterrupt, Terminated: after marking the trial in hand FAIL (``error``: interrupted).
    """
    import optuna

    S = optuna.trial.TrialState
    (defn.dir / "trials").mkdir(parents=True, exist_ok=True)
    counts = {"run": 0, "repeated": 0, "failed": 0, "exhausted": False, "walls": [], "repeats": 0}
    current: list = []  # the trial asked and not yet told
    try:
        while _one_trial(defn, base, st, worker, counts, current):
            _check_stop()
    except (KeyboardInterrupt, Terminated):
        for trial in current:
            with contextlib.suppress(Exception):
                trial.set_user_attr("error", "interrupted")
                st.tell(trial, state=S.FAIL)
        raise
    counts.pop("walls")
    counts.pop("repeats")
    return counts


def _one_trial(defn, base: dict, st, worker: int, counts: dict, current: list) -> bool:
    """Ask, configure, run (or answer from a repeat) and tell one trial; False when the study is done."""
    import optuna

    from acslwl_jax import api
    from acslwl_jax import study as study_lib
    from acslwl_jax.output import objective, store

    S = optuna.trial.TrialState

    def tell(trial, values=None, state=None) -> None:
        st.tell(trial, values, state=state)
        current.clear()

    def fail(trial, message: str, count: bool = True) -> None:
        trial.set_user_attr("error", message)
        tell(trial, state=S.FAIL)
        if count:
            counts["failed"] += 1
            _say(f"trial {trial.number} failed: {message} ({counts['failed']} of search.max_failed="
                 f"{defn.max_failed} failures)")
            if counts["failed"] >= defn.max_failed:
                raise SearchError(f"{counts['failed']} trials failed (search.max_failed={defn.max_failed}); "
                                  f"the last: {message}", code=1)

    with _ask_lock(defn.storage):
        trials = st.get_trials(deepcopy=False)
        running = sum(1 for t in trials if t.state == S.RUNNING)
        if _finished(trials) + running >= defn.n_trials:
            return False
        trial = st.ask(study_lib.distributions(defn))
        current.append(trial)
        for key, value in (("host", socket.gethostname()), ("pid", os.getpid()), ("worker", worker),
                           ("started", time.time())):
            trial.set_user_attr(key, value)
        params = dict(trial.params)
        try:
            cfg = study_lib.trial_config(defn, base, params)
        except ConfigError as err:
            fail(trial, f"ConfigError: {err}")
            return True
        chash = store.config_hash(config_to_dict(cfg))
        trial.set_user_attr("config_hash", chash)
        same = [t for t in trials if t.user_attrs.get("config_hash") == chash and t.state in (S.COMPLETE, S.RUNNING)]
        done_same = [t for t in same if t.state == S.COMPLETE]
        if done_same:
            orig = done_same[0]
            orig_number = orig.user_attrs.get("duplicate_of", orig.number)
            trial.set_user_attr("duplicate_of", orig_number)
            trial.set_user_attr("run_dir", orig.user_attrs.get("run_dir"))
            trial.set_user_attr("claims", orig.user_attrs.get("claims"))
            tell(trial, list(orig.values))
            counts["repeated"] += 1
            counts["repeats"] += 1
            _say(f"trial {trial.number} repeats the configuration of trial {orig_number}: its values reused "
                 f"({_value_text(defn, orig.values)}), not run and not counted")
            if counts["repeats"] >= MAX_REPEATS:
                counts["exhausted"] = True
                return False
            return True
        if same:
            fail(trial, f"the same configuration as trial {same[0].number}, which is running", count=False)
            return True
        rel = f"trials/{trial.number:05d}"
        overrides = study_lib.trial_overrides(defn, params)
        trial.set_user_attr("run_dir", rel)
        trial.set_user_attr("overrides", overrides)
    counts["repeats"] = 0
    run_dir = defn.dir / rel
    try:
        os.mkdir(run_dir)  # exclusive: a trial number's directory is created by its trial only
    except FileExistsError:
        fail(trial, f"its directory {run_dir} exists already", count=False)
        raise SearchError(f"the trial directory {run_dir} exists already (another study in "
                          f"{defn.dir}?); refusing to write into it: use another search.dir") from None
    except OSError as err:
        fail(trial, f"cannot create {run_dir}: {err.strerror}", count=False)
        raise SearchError(f"cannot create the trial directory {run_dir}: {err.strerror}") from None
    t0 = time.perf_counter()
    bar = None
    if defn.workers == 1 and cfg.output.progress:
        from acslwl_jax.cli import _progress_bar

        bar = _progress_bar(cfg)

    def progress(done, total, text):
        _check_stop()
        if bar is not None:
            bar(done, total, text)

    try:
        done = api.run_directory(cfg, run_dir, overrides=overrides, progress=progress)
    except store.RunDirError as err:
        fail(trial, f"RunDirError: {err}", count=False)
        raise SearchError(str(err)) from None
    except Exception as err:  # noqa: BLE001 - a failing configuration fails its trial, not the study
        fail(trial, f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}")
        return True
    finally:
        if bar is not None:
            bar(None, None, None)
    wall = time.perf_counter() - t0
    summary = done[0] if done else json.loads((run_dir / "summary.json").read_text())
    values = objective.values(defn.objective_names, summary.get("claims") or [])
    trial.set_user_attr("claims", _verdicts(summary))
    trial.set_user_attr("wall_s", wall)
    tell(trial, values)
    counts["run"] += 1
    counts["walls"].append(wall)
    k = _finished(st.get_trials(deepcopy=False))
    walls = counts["walls"]
    eta = max(defn.n_trials - k, 0) * (sum(walls) / len(walls)) / defn.workers
    _say(f"trial {k} of {defn.n_trials} finished (trial {trial.number}, {_fmt_s(wall)}): "
         f"{_value_text(defn, values)}; ETA {_fmt_s(eta)}")
    return True


# ----------------------------------------------------------------------------------------------
# Entry points


def _parser():
    import argparse

    p = argparse.ArgumentParser(prog=PROG, description="The design-space search: an Optuna study over acslwl-run "
                                "configurations (docs/sweeps.md).")
    p.add_argument("overrides", nargs="*", help="search=NAME|PATH.yaml, search.KEY=VALUE, and configuration "
                   "overrides of every trial (as acslwl-run)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (search.workers)")
    p.add_argument("--show", action="store_true", help="print the resolved study definition and exit")
    p.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--lock-fd", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--state", default=None, help=argparse.SUPPRESS)
    return p


def _worker_main(args) -> int:
    """A worker process started by :func:`main`: it shares the study lock's open file."""
    from acslwl_jax import study as study_lib

    state = json.loads(args.state)
    defn = study_lib.Definition.from_dict(state["definition"])
    try:
        fcntl.flock(args.lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # the same open file: holds already
    except OSError:
        _fail("a worker must be started by acslwl-search (it shares the study lock)")
    st, _ = _open_study(defn, state["base"], state["n_existing"], args.worker)
    try:
        counts = run_worker(defn, state["base"], st, args.worker)
    except SearchError as err:
        _fail(str(err), err.code)
    except KeyboardInterrupt:
        return 130
    except Terminated as sig:
        return 128 + sig.signum
    return 3 if counts["exhausted"] else 0


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``acslwl-search`` (module docstring). Returns the exit status."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    _STOP["signum"] = None
    try:
        if args.worker is not None:
            return _worker_main(args)
        return _search(args)
    except Terminated as sig:  # before the study was opened: nothing to mark
        print(f"{PROG}: {'terminated' if sig.signum == signal.SIGTERM else 'interrupted'}", file=sys.stderr)
        return 128 + sig.signum
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _search(args) -> int:
    overrides = list(args.overrides)
    if args.workers is not None:
        overrides.append(f"search.workers={args.workers}")
    try:
        defn, base = _prepare(overrides, check_dirs=not args.show)
    except ConfigError as err:
        _fail(str(err))
    except SearchError as err:
        _fail(str(err), err.code)
    if args.show:
        import yaml

        print(yaml.safe_dump(defn.as_dict(), sort_keys=False), end="")
        return 0
    procs: list[subprocess.Popen] = []
    st = None
    lock_fd = None
    code = 0
    try:
        lock_fd = acquire_study_lock(defn.storage)
        from acslwl_jax import study as study_lib

        for note in study_lib.repair_journal(defn.storage):
            _say(note)
        st, n_existing = _open_study(defn, base, create=True)
        for note in recover(st, defn):
            _say(note)
        added = enqueue_points(st, defn)
        if added:
            _say(f"enqueued the points {', '.join(added)}")
        k = _finished(st.get_trials(deepcopy=False))
        _say(f"study {defn.name} ({defn.storage}): {k} of {defn.n_trials} trials finished; "
             f"{'running' if k < defn.n_trials else 'nothing to run'}"
             f"{f' with {defn.workers} worker(s)' if k < defn.n_trials else ''}")
        if k < defn.n_trials:
            state = json.dumps({"definition": defn.as_dict(), "base": base, "n_existing": n_existing})
            for w in range(1, defn.workers):
                procs.append(subprocess.Popen(
                    [sys.executable, "-m", "acslwl_jax.search", "--worker", str(w), "--lock-fd", str(lock_fd),
                     "--state", state], pass_fds=(lock_fd,)))
            counts = run_worker(defn, base, st, 0)
            for p in procs:
                rc = p.wait()
                if rc not in (0, 3):
                    code = code or (rc if rc in (1, 2) else 1)
            if counts["exhausted"] or any(p.returncode == 3 for p in procs):
                _say(f"warning: the sampler proposed {MAX_REPEATS} finished configurations in a row; the space looks "
                     f"exhausted at {_finished(st.get_trials(deepcopy=False))} distinct configurations")
    except ConfigError as err:
        _fail(str(err))
    except SearchError as err:
        code = err.code
        print(f"{PROG}: error: {err}", file=sys.stderr, flush=True)
    except (KeyboardInterrupt, Terminated) as sig:
        code = 128 + getattr(sig, "signum", signal.SIGINT)
        print(f"{PROG}: {'terminated' if code == 143 else 'interrupted'}; the trial in hand is marked FAIL "
              "(run the same command to resume)", file=sys.stderr, flush=True)
    finally:
        for p in procs:
            if p.poll() is None:
                with contextlib.suppress(OSError):
                    p.send_signal(signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=60)
        if st is not None:
            _report(st, defn)
        if lock_fd is not None:
            os.close(lock_fd)  # after the tables: the next invocation finds them written
    return code


def _report(st, defn) -> None:
    """Write the tables and print the Pareto front (or the best trial)."""
    from acslwl_jax import study as study_lib

    try:
        paths, front = study_lib.write_tables(st, defn)
    except OSError as err:
        print(f"{PROG}: error: cannot write the results tables in {defn.dir}: {err.strerror}", file=sys.stderr)
        return
    k = _finished(st.get_trials(deepcopy=False))
    _say(f"study {defn.name}: {k} of {defn.n_trials} trials finished; results {paths['csv']}; "
         f"{'Pareto front' if len(defn.objectives) > 1 else 'best trial'} ({len(front)}) {paths['pareto']}")
    if len(front):
        for _, row in front.iterrows():
            _say(f"  trial {row['trial']}: " + ", ".join(f"{n}={row[n]:.4g}" for n in defn.objective_names)
                 + f" ({row['run_dir']})")


def run() -> None:
    """The ``acslwl-search`` console script."""
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    run()
