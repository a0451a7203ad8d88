"""Storage: the run-directory protocol (one owner, staged files, checked resume) and atomic writes.

A *run directory* is written whole or not at all, by one owner at a time (:class:`RunDirectory`):

1. **One owner.** The job takes an exclusive ``fcntl.flock`` on ``DIR/.lock`` for its whole life
   (compute included). A second job on the same directory fails at once with one line
   (:class:`RunDirBusy`, exit status 2 at the CLI), or waits for the lock with ``wait=True``
   (``output.wait=true``). The kernel drops the lock when its process dies, so the lock of a killed
   job is never stale; the file only records the owner's pid for the message.
2. **Staged files.** Every file is written into ``DIR/.staging-<pid>/`` and moved into ``DIR`` by
   :meth:`RunDirectory.commit`, which writes ``DONE`` last. ``DONE`` holds a manifest (every file's
   size and SHA-256) and the hash of the resolved configuration, so a directory with ``DONE`` holds
   exactly one job's files (:func:`verify`), and a directory without it is unfinished, whatever else
   it holds.
3. **Recovery under the lock.** Before a job writes, it removes what a killed job left: staging
   directories, the entries of an interrupted commit (journal ``DIR/.commit``), result files beside
   no ``DONE``, and a ``FAILED`` marker of an earlier attempt. Only names this protocol writes are
   removed, never other files of the directory.
4. **Checked resume.** A directory with ``DONE`` is skipped only when its configuration hash is the
   job's (:func:`config_hash`: the resolved configuration without the keys of :data:`HASH_EXCLUDED`,
   which change no number); otherwise :class:`ConfigMismatch` names the differing keys.
5. **Failures are marked.** A job that raises leaves ``DIR/FAILED`` (JSON: the error) and no
   ``DONE``; the aggregation reports it.

Every file is created with the process umask (``0o666 & ~umask``; ``mkstemp`` alone gives 0600), and
single files are written atomically (temporary file in the same directory + ``os.replace``).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import io
import json
import math
import os
import pathlib
import shutil
import socket
import tempfile
import time
import traceback
import uuid
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

DONE = "DONE"
FAILED = "FAILED"
LOCK = ".lock"
JOURNAL = ".commit"
STAGING_PREFIX = ".staging-"
# Entries a job of this package writes into a run directory; only these (and the entries named by an
# interrupted commit's journal) are ever removed from an unfinished directory.
RESULT_NAMES = ("seeds.parquet", "steps.parquet", "cpts.npz", "cpts", "summary.json", "run.json",
                "phase1_edges.parquet", "phase1.json", "figures", ".hydra", FAILED, JOURNAL)
# Keys left out of the configuration hash: where and how results are written, the chunking and
# sharding of the seed axis (per-seed numbers do not depend on them: docs/model-choices.md), and the
# retired search.n_trials that the run.json of older runs holds (so their hashes stay the same).
HASH_EXCLUDED = ("output", "experiment.chunk_size", "experiment.shard", "search")
DONE_FORMAT = 2


class RunDirError(RuntimeError):
    """A run directory that cannot be used as asked; the message is one line (exit status 2)."""


class RunDirBusy(RunDirError):
    """Another live process holds the run directory's lock."""


class ConfigMismatch(RunDirError):
    """The finished job in the directory ran another configuration; ``keys`` lists the differences."""

    def __init__(self, message: str, keys: list[str]):
        super().__init__(message)
        self.keys = keys


# ----------------------------------------------------------------------------------------------
# File modes


def umask() -> int:
    """The process umask (read without changing it for longer than one call)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Mode of a new file under the process umask, as ``open()`` would give: ``0o666 & ~umask``."""
    return 0o666 & ~umask()


# ----------------------------------------------------------------------------------------------
# Atomic single files


def atomic_write_bytes(path: os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same directory and a rename, so a crash
    leaves either the old file or the new one, never half a file. The file gets the umask's mode."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, file_mode())  # mkstemp creates 0600; collaborators must read results
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_parquet(df: pd.DataFrame, path: os.PathLike, table: str | None = None) -> None:
    """Atomic parquet write. With ``table`` (``"seeds"``, ``"steps"``) the schema carries the data
    dictionary (:func:`acslwl_jax.output.schema.to_arrow`; an undescribed column raises)."""
    buf = io.BytesIO()
    if table is None:
        df.to_parquet(buf, index=False)
    else:
        import pyarrow.parquet as pq

        from acslwl_jax.output import schema

        pq.write_table(schema.to_arrow(df, table), buf)
    atomic_write_bytes(path, buf.getvalue())


def write_json(obj, path: os.PathLike) -> None:
    """Atomic JSON write (NaN written as null)."""
    atomic_write_bytes(path, json.dumps(_jsonable(obj), indent=2, allow_nan=False).encode())


def write_npz(path: os.PathLike, **arrays) -> None:
    """Atomic compressed npz write."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# ----------------------------------------------------------------------------------------------
# Configuration hash


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists stay values)."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = list(value) if isinstance(value, tuple) else value
    return out


def hashed_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """The flat ``{dotted key: value}`` view of a resolved configuration that :func:`config_hash`
    hashes: every key except those under :data:`HASH_EXCLUDED`."""
    flat = flatten(config)
    return {k: v for k, v in sorted(flat.items())
            if not any(k == ex or k.startswith(ex + ".") for ex in HASH_EXCLUDED)}


def config_hash(config: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of the canonical JSON of :func:`hashed_config` (sorted keys, floats by repr)."""
    text = json.dumps(_jsonable(hashed_config(config)), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def config_diff(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """Dotted keys whose hashed values differ between two configurations (sorted)."""
    a, b = _jsonable(hashed_config(old)), _jsonable(hashed_config(new))
    return sorted(k for k in set(a) | set(b) if a.get(k, "<unset>") != b.get(k, "<unset>"))


# ----------------------------------------------------------------------------------------------
# Manifests


def _sha256(path: pathlib.Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def manifest(root: os.PathLike) -> dict[str, dict[str, Any]]:
    """``{relative path: {"size", "sha256"}}`` of every file under ``root`` (sorted)."""
    root = pathlib.Path(root)
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            out[p.relative_to(root).as_posix()] = {"size": p.stat().st_size, "sha256": _sha256(p)}
    return out


def read_done(path: os.PathLike) -> dict | None:
    """The parsed ``DONE`` of a run directory, ``{}`` for an old-format (non-JSON or manifest-less)
    marker, or None when there is none."""
    done = pathlib.Path(path) / DONE
    if not done.is_file():
        return None
    try:
        data = json.loads(done.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def verify(path: os.PathLike) -> list[str]:
    """Problems of a finished run directory: files of ``DONE``'s manifest missing or changed.

    Returns:
      one text per problem; empty when the directory holds exactly what its ``DONE`` lists (or has
      no ``DONE`` at all: an unfinished directory is not inconsistent, it is unfinished).
    """
    root = pathlib.Path(path)
    done = read_done(root)
    if done is None:
        return []
    files = done.get("files")
    if not isinstance(files, dict):
        return ["DONE has no manifest (written by an older version)"]
    problems = []
    for rel, meta in files.items():
        p = root / rel
        if not p.is_file():
            problems.append(f"{rel} is missing")
        elif p.stat().st_size != meta.get("size") or _sha256(p) != meta.get("sha256"):
            problems.append(f"{rel} differs from the file DONE lists")
    return problems


# ----------------------------------------------------------------------------------------------
# The run directory


def _remove(p: pathlib.Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


def _fsync_dir(path: pathlib.Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def check_writable(path: os.PathLike) -> pathlib.Path:
    """Create ``path`` (and parents) if needed and prove it writable with a probe file.

    Raises:
      RunDirError: one line naming the directory and the reason (e.g. a parent is a file, a read-only
        mount, no permission).
    """
    path = pathlib.Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".probe-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        reason = err.strerror or type(err).__name__
        where = f" ({err.filename})" if err.filename and str(err.filename) != str(path) else ""
        raise RunDirError(f"output directory {path} is not writable: {reason}{where}") from None
    return path


def check_free_space(path: os.PathLike, needed_bytes: int) -> None:
    """Raise :class:`RunDirError` when the file system of ``path`` has less than ``needed_bytes``
    free (``shutil.disk_usage``)."""
    free = shutil.disk_usage(path).free
    if free < needed_bytes:
        raise RunDirError(f"output directory {path} has {_size(free)} free, the run needs about "
                          f"{_size(needed_bytes)}; free space or choose another output.dir")


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"  # pragma: no cover


class RunDirectory:
    """The run-directory protocol as a context manager (module docstring).

    Usage::

        with RunDirectory(out_dir, config_dict, resume=True, wait=False) as rd:
            if rd.finished:
                ...  # skipped: the same configuration already finished here; nothing is touched
            else:
                write_files_into(rd.staging)
                rd.commit()

    Args:
      path: the run directory (created if needed).
      config: the resolved configuration as a nested dict (``config_to_dict``); hashed with
        :func:`config_hash` and stored in ``DONE``.
      resume: a finished directory with the same configuration is skipped (``rd.finished``); with
        False it is an error (never overwrite results).
      wait: block until another owner releases the lock instead of failing.
      overwrite: a finished directory is replaced (under the lock: its ``DONE`` is removed first,
        then its files, and the new job's files are committed); ``resume`` is then ignored.

    Raises (on entry):
      RunDirError: the directory cannot be created or written; finished and ``resume=False``.
      RunDirBusy: another live process holds the lock (and ``wait=False``).
      ConfigMismatch: finished with another configuration (the message names the keys).
    """

    def __init__(self, path: os.PathLike, config: Mapping[str, Any], resume: bool = True,
                 wait: bool = False, overwrite: bool = False):
        self.path = pathlib.Path(path)
        self.config = dict(config)
        self.hash = config_hash(self.config)
        self.resume = resume
        self.wait = wait
        self.overwrite = overwrite
        self.finished = False
        self.committed = False
        self.staging: pathlib.Path | None = None
        self.run_id = uuid.uuid4().hex
        self._fd: int | None = None

    # -- lock --------------------------------------------------------------------------------
    def _lock(self) -> None:
        check_writable(self.path)
        lock = self.path / LOCK
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, file_mode())
        except OSError as err:
            raise RunDirError(f"cannot open the lock file {lock}: {err.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if self.wait else fcntl.LOCK_NB))
        except OSError as err:
            if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                os.close(fd)
                raise RunDirError(f"cannot lock {lock}: {err.strerror}") from None
            owner = ""
            with contextlib.suppress(OSError, ValueError):
                info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
                owner = f" (pid {info.get('pid')} on {info.get('host')}, since {info.get('since')})"
            os.close(fd)
            raise RunDirBusy(f"{self.path} is in use by another run{owner}; wait for it to finish, "
                             "or add output.wait=true to queue behind it") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                  "since": time.strftime("%Y-%m-%dT%H:%M:%S")}).encode(), 0)
        self._fd = fd

    def _unlock(self) -> None:
        # The lock file stays: unlinking it would let a waiter lock a deleted inode while a newcomer
        # locks a fresh file, two owners at once.
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, 0)
            os.close(self._fd)
            self._fd = None

    # -- recovery ----------------------------------------------------------------------------
    def _recover(self) -> None:
        """Remove what a killed or failed job left (we hold the lock, DONE is absent)."""
        for p in self.path.glob(STAGING_PREFIX + "*"):
            _remove(p)
        journal = self.path / JOURNAL
        names: list[str] = list(RESULT_NAMES)
        with contextlib.suppress(OSError, ValueError):
            listed = json.loads(journal.read_text())
            names += [n for n in listed if isinstance(n, str) and "/" not in n and n not in ("", ".", "..")]
        for name in names:
            if name in (LOCK,):
                continue
            _remove(self.path / name)
        for p in self.path.glob(".*.tmp"):  # atomic writes cut short
            _remove(p)

    def _check_finished(self, done: dict) -> None:
        old_hash = done.get("config_hash")
        if not self.resume:
            raise RunDirError(f"{self.path} holds a finished job (DONE exists) and output.resume=false: "
                              "refusing to overwrite it; choose another output.dir or remove it")
        old = done.get("config")
        if old_hash is None and not isinstance(old, dict):
            # A DONE of an older version: its run.json holds the resolved configuration.
            with contextlib.suppress(OSError, ValueError, AttributeError):
                old = json.loads((self.path / "run.json").read_text()).get("config")
            old_hash = config_hash(old) if isinstance(old, dict) else None
        if old_hash == self.hash:
            self.finished = True
            return
        if not isinstance(old, dict):
            raise ConfigMismatch(f"{self.path} holds a finished job written without a configuration "
                                 "hash (older version): cannot check that it ran this configuration; "
                                 "choose another output.dir or remove it", [])
        keys = config_diff(old, self.config)
        a, b = flatten(old), flatten(self.config)
        shown = ", ".join(f"{k} (finished: {_short(a.get(k, '<unset>'))}, now: {_short(b.get(k, '<unset>'))})"
                          for k in keys[:6])
        more = f" and {len(keys) - 6} more" if len(keys) > 6 else ""
        raise ConfigMismatch(f"{self.path} holds a finished job with another configuration: {shown}{more}; "
                             "choose another output.dir, or remove the directory to re-run", keys)

    # -- context -----------------------------------------------------------------------------
    def __enter__(self) -> RunDirectory:
        self._lock()
        try:
            done = read_done(self.path)
            if done is not None and self.overwrite:
                _remove(self.path / DONE)  # first: from here on the directory is unfinished
                _fsync_dir(self.path)
                done = None
            if done is not None:
                self._check_finished(done)
                return self
            self._recover()
            self.staging = self.path / f"{STAGING_PREFIX}{os.getpid()}"
            self.staging.mkdir()
        except BaseException:
            self._unlock()
            raise
        return self

    def commit(self, extra: Mapping[str, Any] | None = None) -> dict:
        """Move the staged files into the directory and write ``DONE`` last.

        A crash before ``DONE`` leaves an unfinished directory that the next owner cleans (the
        journal ``.commit`` names the entries being moved).

        Returns:
          the ``DONE`` record (manifest, configuration and its hash, run id, time).
        """
        if self.staging is None or self.committed:
            raise RunDirError(f"{self.path}: nothing staged to commit")
        files = manifest(self.staging)
        entries = sorted(p.name for p in self.staging.iterdir())
        write_json(entries, self.path / JOURNAL)
        for name in entries:
            target = self.path / name
            if target.exists():
                _remove(target)
            os.replace(self.staging / name, target)
        # The staging directory is empty now: remove it before DONE, so that a kill between the two
        # can never leave a DONE beside a staging directory.
        _remove(self.staging)
        _fsync_dir(self.path)
        record = {"format": DONE_FORMAT, "finished": time.time(), "run_id": self.run_id,
                  "config_hash": self.hash, "config": self.config, "files": files, **(extra or {})}
        write_json(record, self.path / DONE)
        _remove(self.path / JOURNAL)
        _fsync_dir(self.path)
        self.committed = True
        return record

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if self.staging is not None and not self.committed:
                _remove(self.staging)
                if exc is not None and not isinstance(exc, _NOT_FAILURES):
                    mark_failed(self.path, exc)
        finally:
            self._unlock()


def _not_failures() -> tuple[type, ...]:
    from acslwl_jax.errors import ConfigError

    # Refusals before compute (bad input, no room, busy) are not failed jobs: no FAILED marker.
    return (SystemExit, GeneratorExit, RunDirError, ConfigError)


_NOT_FAILURES = _not_failures()


def save_directory(path: os.PathLike, config: Mapping[str, Any], write, *, overwrite: bool = False,
                   wait: bool = False, extra: Mapping[str, Any] | None = None) -> dict:
    """Write a whole run directory in one call (the protocol of :class:`RunDirectory`):
    ``write(staging_dir)`` writes the files, then they are committed with ``DONE`` last.

    Args:
      path: the run directory.
      config: the resolved configuration (nested dict), hashed into ``DONE``.
      write: ``write(pathlib.Path) -> None``, writing every file into the given directory.
      overwrite: replace a finished directory; else a finished one is an error.
      wait: wait for another owner instead of failing.
      extra: more fields for ``DONE``.

    Returns:
      the ``DONE`` record.

    Raises:
      RunDirError: finished and not ``overwrite``; not writable; in use (RunDirBusy).
    """
    with RunDirectory(path, config, resume=False, wait=wait, overwrite=overwrite) as rd:
        write(rd.staging)
        return rd.commit(extra)


def mark_failed(path: os.PathLike, exc: BaseException) -> None:
    """Write ``DIR/FAILED``: the error of a job that raised (type, message, last traceback lines)."""
    with contextlib.suppress(OSError):
        tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
        write_json({"error": type(exc).__name__, "message": str(exc).splitlines()[0] if str(exc) else "",
                    "traceback": "".join(tb[-6:]), "time": time.time(), "pid": os.getpid()},
                   pathlib.Path(path) / FAILED)


def read_failed(path: os.PathLike) -> dict | None:
    """The ``FAILED`` marker of a run directory (None when there is none)."""
    p = pathlib.Path(path) / FAILED
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
        return data if isinstance(data, dict) else {"message": str(data)}
    except (OSError, ValueError):
        return {"message": "(unreadable FAILED marker)"}


def _short(value: Any) -> str:
    text = json.dumps(_jsonable(value))
    return text if len(text) <= 40 else text[:37] + "..."
