"""Storage: the run-directory protocol (one owner, staged files, checked resume) and atomic writes.

A *run directory* is written whole or not at all, by one owner at a time (:class:`RunDirectory`),
and the engine never touches an entry of it that it cannot prove it wrote:

1. **Own entries only.** Before anything is touched (before the lock file is even created), every
   entry of an unfinished directory must be one the engine can prove it wrote: its lock file, its
   staging directories (``.staging-<pid>``), the temporary files of its atomic writes, its
   ``FAILED`` marker, and the entries named in its ownership record ``.owned`` (written before a
   commit moves files in, and kept) or in an older version's commit journal ``.commit``. Files
   that the caller's framework writes there (``edge_files``: Hydra's job log ``acslwl-run.log``,
   ``multirun.yaml``) are allowed and never removed. Any other entry (a user's ``figures/``, a
   symbolic link ``.lock``) is *foreign*: the directory is refused with one line naming it
   (:class:`ForeignEntries`, exit status 2 at the CLI) and nothing in it is changed.
2. **One owner.** The job takes an exclusive ``fcntl.flock`` on ``DIR/.lock`` for its whole life
   (compute included). A second job on the same directory fails at once with one line
   (:class:`RunDirBusy`, exit status 2 at the CLI), or waits for the lock with ``wait=True``
   (``output.wait=true``). The kernel drops the lock when its process dies, so the lock of a killed
   job is never stale; the file only records the owner's pid for the message.
3. **Staged files.** Every file is written into ``DIR/.staging-<pid>/`` and moved into ``DIR`` by
   :meth:`RunDirectory.commit`, which writes ``.owned`` first and ``DONE`` last. ``DONE`` holds a
   manifest (every file's size and SHA-256) and the hash of the resolved configuration, so a
   directory with ``DONE`` holds exactly one job's files (:func:`verify`), and a directory without
   it is unfinished, whatever else it holds.
4. **Recovery under the lock.** Before a job writes, it removes what a killed or failed job left:
   staging directories, temporary files, the entries named in ``.owned`` (and ``.commit``), and a
   ``FAILED`` marker of an earlier attempt. Nothing else is removed (point 1: nothing else is there).
5. **Checked resume.** A directory with ``DONE`` is skipped only when its configuration hash is the
   job's (:func:`config_hash`: the resolved configuration without the keys of :data:`HASH_EXCLUDED`,
   which change no number) and its files match ``DONE``'s manifest (:func:`check_done`: sizes, then
   SHA-256); otherwise :class:`ConfigMismatch` names the differing keys, or :class:`Damaged` the file.
6. **Failures are marked.** A job that raises, or is interrupted (:func:`abort_active`, SIGINT /
   SIGTERM at the CLI), leaves ``DIR/FAILED`` (JSON: the error and a ``reason``: ``error``, ``io`` or
   ``interrupted``) and no ``DONE``; the aggregation reports it.

No file in a run directory is written through a symbolic link: single files are written atomically
(a temporary file created with ``O_EXCL | O_NOFOLLOW`` in the same directory, then ``os.replace``,
which replaces a link instead of following it), streamed files are created with
:func:`create_file` (``O_EXCL | O_NOFOLLOW``), and the lock file is opened with ``O_NOFOLLOW`` and
refused unless it is a regular file with one link. Every file is created with the process umask
(``0o666 & ~umask``; ``mkstemp`` alone gives 0600).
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
import re
import shutil
import socket
import stat
import tempfile
import threading
import time
import traceback
import uuid
import weakref
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import pandas as pd

DONE = "DONE"
FAILED = "FAILED"
LOCK = ".lock"
OWNED = ".owned"  # the ownership record: the entries this engine moved into the directory
JOURNAL = ".commit"  # an older version's commit journal (read, never written)
STAGING_PREFIX = ".staging-"
_STAGING = re.compile(r"\.staging-[0-9]+")
# Temporary files of this module's atomic writes into a run directory itself (mkstemp: prefix
# ".NAME.", 8 characters, ".tmp") and of check_writable's probe.
_TEMPORARY = re.compile(r"\.(?:DONE|FAILED|\.owned|\.commit)\.[a-z0-9_]{8}\.tmp|\.probe-[a-z0-9_]{8}")
# Keys left out of the configuration hash: where and how results are written, the chunking and
# sharding of the seed axis (per-seed numbers do not depend on them: docs/model-choices.md), and the
# retired search.n_trials that the run.json of older runs holds (so their hashes stay the same).
HASH_EXCLUDED = ("output", "experiment.chunk_size", "experiment.shard", "experiment.workers", "search")
DONE_FORMAT = 2
OWNED_FORMAT = 1
_RECORD_LIMIT = 64 * 2**20  # the most bytes read from DONE, .owned, FAILED or .lock


class RunDirError(RuntimeError):
    """A run directory that cannot be used as asked; the message is one line (exit status 2)."""


class RunDirBusy(RunDirError):
    """Another live process holds the run directory's lock."""


class ForeignEntries(RunDirError):
    """The directory holds entries this engine cannot prove it wrote; ``names`` lists them."""

    def __init__(self, message: str, names: list[str]):
        super().__init__(message)
        self.names = names


class Damaged(RunDirError):
    """A finished directory whose files do not match ``DONE``'s manifest; ``problems`` lists them."""

    def __init__(self, message: str, problems: list[str]):
        super().__init__(message)
        self.problems = problems


class RunWriteError(RunDirError):
    """An operating-system error (no space left, I/O error, ...) while a job wrote its directory."""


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


def path_component(text: str) -> str:
    """``text`` as one file name that cannot leave its directory (a sweep job's directory name from
    its override values, the ``acslwl_dirname`` resolver of ``conf/config.yaml``): ``%`` -> ``%25``,
    ``/`` -> ``%2F``, NUL -> ``%00``, and a name of dots only (``..``) with every dot as ``%2E``; other
    names are unchanged, ``""`` included (Hydra: the sweep directory itself). Reversible with
    ``urllib.parse.unquote``."""
    text = str(text).replace("%", "%25").replace("/", "%2F").replace("\0", "%00")
    if text and set(text) == {"."}:
        text = "%2E" * len(text)
    return text


def create_file(path: os.PathLike):
    """A new file at ``path``, open for binary writing: created with ``O_EXCL | O_NOFOLLOW`` (never
    an existing file, never through a symbolic link) and the umask's mode. Raises ``OSError``
    (``FileExistsError`` for any existing entry, a link included)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
    return os.fdopen(fd, "wb")


def _read_record(path: pathlib.Path, limit: int = _RECORD_LIMIT) -> bytes | None:
    """The bytes of a small regular file, read without following a symbolic link; None when it is
    missing, a link, not a regular file or larger than ``limit``."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | getattr(os, "O_NONBLOCK", 0))
    except OSError:
        return None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size > limit:
            return None
        chunks, left = [], st.st_size + 1
        while left > 0:
            block = os.read(fd, min(left, 1 << 20))
            if not block:
                break
            chunks.append(block)
            left -= len(block)
        return b"".join(chunks)
    except OSError:
        return None
    finally:
        os.close(fd)


def _read_json_record(path: pathlib.Path) -> Any:
    """The parsed JSON of :func:`_read_record` (None when missing or not JSON)."""
    data = _read_record(path)
    if data is None:
        return None
    try:
        return json.loads(data.decode())
    except (UnicodeDecodeError, ValueError):
        return None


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
    marker, or None when there is none. A ``DONE`` that is a symbolic link is read as ``{}``
    (never followed)."""
    done = pathlib.Path(path) / DONE
    try:
        os.lstat(done)
    except OSError:
        return None
    data = _read_json_record(done)
    return data if isinstance(data, dict) else {}


def _plain_name(name: Any) -> bool:
    """A single path component: no separator, not ``.``/``..``, not empty."""
    return isinstance(name, str) and name not in ("", ".", "..") and "/" not in name and "\0" not in name


def _relative_ok(rel: Any) -> bool:
    return isinstance(rel, str) and not rel.startswith("/") and all(_plain_name(c) for c in rel.split("/"))


def verify(path: os.PathLike) -> list[str]:
    """Problems of a finished run directory: ``DONE`` itself, and the files of its manifest missing,
    replaced or changed.

    The sizes of all files are compared first (cheap: a truncated, grown or deleted file), then,
    only when every size matches, their SHA-256. A file replaced by a symbolic link is a problem
    (never followed). ``DONE``'s configuration must match its configuration hash.

    Returns:
      one line per problem, each naming the file; empty when the directory holds exactly what its
      ``DONE`` lists (or has no ``DONE`` at all: an unfinished directory is not inconsistent, it is
      unfinished).
    """
    root = pathlib.Path(path)
    done = read_done(root)
    if done is None:
        return []
    files = done.get("files")
    if not isinstance(files, dict) or not all(isinstance(m, dict) for m in files.values()):
        return ["DONE holds no manifest (unreadable, or written by an older version)"]
    problems = []
    config, chash = done.get("config"), done.get("config_hash")
    if isinstance(config, dict) and chash is not None and config_hash(config) != chash:
        problems.append("DONE's configuration does not match its configuration hash (DONE was edited)")
    for rel in files:
        if not _relative_ok(rel):
            problems.append(f"DONE lists {rel!r}, which is not a path inside the directory")
    for rel, meta in files.items():  # sizes first: no hashing of a directory that is already wrong
        if not _relative_ok(rel):
            continue
        try:
            st = os.lstat(root / rel)
        except OSError:
            problems.append(f"{rel} is missing")
            continue
        if not stat.S_ISREG(st.st_mode):
            kind = "a symbolic link" if stat.S_ISLNK(st.st_mode) else "not a regular file"
            problems.append(f"{rel} is {kind}, not the file DONE lists")
        elif st.st_size != meta.get("size"):
            problems.append(f"{rel} has {st.st_size} bytes, DONE lists {meta.get('size')}")
    if problems:
        return problems
    for rel, meta in files.items():
        if _sha256(root / rel) != meta.get("sha256"):
            problems.append(f"{rel} differs from the file DONE lists (SHA-256)")
    return problems


def check_done(path: os.PathLike) -> dict:
    """The ``DONE`` record of a finished, intact run directory.

    Raises:
      RunDirError: ``path`` holds no ``DONE`` (one line).
      Damaged: a problem of :func:`verify` (one line naming the first file; ``problems`` has all).
    """
    root = pathlib.Path(path)
    done = read_done(root)
    if done is None:
        raise RunDirError(f"{root} is not a finished run (no DONE)")
    problems = verify(root)
    if problems:
        more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise Damaged(f"{root} is damaged: {problems[0]}{more}; re-run the job (remove its DONE, or the "
                      "directory), or read it unchecked (verify=False; acslwl-aggregate --no-verify)", problems)
    return done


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


# ----------------------------------------------------------------------------------------------
# What the engine wrote: its records and the entries they name


def named_entries(path: os.PathLike) -> set[str]:
    """Top-level entries of a run directory that this engine's own records name: the ownership
    record ``.owned``, an older version's commit journal ``.commit`` and ``DONE``'s manifest."""
    root = pathlib.Path(path)
    names: set[str] = set()
    owned = _read_json_record(root / OWNED)
    if isinstance(owned, dict) and isinstance(owned.get("entries"), list):
        names.update(n for n in owned["entries"] if _plain_name(n))
    journal = _read_json_record(root / JOURNAL)
    if isinstance(journal, list):
        names.update(n for n in journal if _plain_name(n))
    done = read_done(root)
    if done and isinstance(done.get("files"), dict):
        names.update(rel.split("/")[0] for rel in done["files"] if _relative_ok(rel))
    return names - {LOCK, DONE, OWNED, JOURNAL, FAILED}


def _lock_ok(p: pathlib.Path, st: os.stat_result) -> bool:
    """A lock file of this engine: a regular file with one link, empty or holding the owner's JSON."""
    if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
        return False
    data = _read_record(p, limit=4096)
    if data is None:
        return False
    if not data.strip():
        return True
    try:
        info = json.loads(data.decode())
    except (UnicodeDecodeError, ValueError):
        return False
    return isinstance(info, dict) and "pid" in info


def foreign_entries(path: os.PathLike, edge_files: Iterable[str] = ()) -> list[str]:
    """Entries of a run directory that this engine cannot prove it wrote (module docstring, point 1).

    Args:
      path: the run directory (missing or not a directory: nothing is foreign).
      edge_files: names of regular files the caller's framework writes there (Hydra's job log,
        ``multirun.yaml``): allowed, never removed.

    Returns:
      the foreign names, sorted (a link or a hard-linked file named ``.lock`` included).
    """
    root = pathlib.Path(path)
    try:
        names = sorted(os.listdir(root))
    except OSError:
        return []
    named = named_entries(root)  # read before the entries are looked at (a commit names them first)
    edge = set(edge_files)
    foreign = []
    for name in names:
        p = root / name
        try:
            st = os.lstat(p)
        except FileNotFoundError:  # removed meanwhile by the owner
            continue
        regular = stat.S_ISREG(st.st_mode)
        if name == LOCK:
            ok = _lock_ok(p, st)
        elif name == DONE:
            ok = regular
        elif name in (OWNED, JOURNAL, FAILED):
            ok = regular and _read_json_record(p) is not None
        elif _STAGING.fullmatch(name):
            ok = stat.S_ISDIR(st.st_mode)
        elif _TEMPORARY.fullmatch(name):
            ok = regular
        elif name in named:
            ok = True
        else:
            ok = name in edge and regular
        if not ok:
            foreign.append(name)
    return foreign


def _describe(root: pathlib.Path, name: str) -> str:
    try:
        st = os.lstat(root / name)
    except OSError:
        return name
    if stat.S_ISLNK(st.st_mode):
        return f"{name} (a symbolic link)"
    if stat.S_ISDIR(st.st_mode):
        return f"{name}/"
    if stat.S_ISREG(st.st_mode) and st.st_nlink > 1:
        return f"{name} (a file with other hard links)"
    return name


def _foreign_error(root: pathlib.Path, names: list[str]) -> ForeignEntries:
    shown = ", ".join(_describe(root, n) for n in names[:3])
    more = f" and {len(names) - 3} more" if len(names) > 3 else ""
    return ForeignEntries(f"{root} holds {shown}{more}, which this engine did not write (none of its "
                          "records names it): refusing to use the directory, nothing in it was changed; "
                          "move it away or choose another output directory", names)


def check_owned(path: os.PathLike, edge_files: Iterable[str] = (), finished_ok: bool = True) -> None:
    """Refuse a run directory holding foreign entries, touching nothing (:func:`foreign_entries`).

    Args:
      path: the run directory; edge_files: as in :func:`foreign_entries`.
      finished_ok: a finished directory (``DONE``) may hold other entries (nothing of it will be
        changed), except a foreign lock file.

    Raises:
      ForeignEntries: one line naming the entries.
    """
    root = pathlib.Path(path)
    foreign = foreign_entries(root, edge_files)
    if finished_ok and read_done(root) is not None:
        foreign = [n for n in foreign if n in (LOCK, DONE)]  # DONE is foreign when it is not a regular file
    if foreign:
        raise _foreign_error(root, foreign)


# ----------------------------------------------------------------------------------------------
# The run directory

_ACTIVE: weakref.WeakSet = weakref.WeakSet()  # the run directories this process owns now
_ACTIVE_LOCK = threading.Lock()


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
      resume: a finished directory with the same configuration is skipped (``rd.finished``) once its
        files match its manifest (:func:`check_done`); with False it is an error (never overwrite
        results).
      wait: block until another owner releases the lock instead of failing.
      overwrite: a finished directory is replaced (under the lock: ``.owned`` is written to name its
        files, its ``DONE`` is removed, then its files, and the new job's files are committed);
        ``resume`` is then ignored.
      edge_files: names of files the caller's framework writes into the directory (Hydra's job log,
        ``multirun.yaml``): they do not make it foreign and are never removed.

    Raises (on entry):
      ForeignEntries: the directory holds entries this engine did not write (nothing is touched).
      RunDirError: the directory cannot be created or written; finished and ``resume=False``.
      RunDirBusy: another live process holds the lock (and ``wait=False``).
      ConfigMismatch: finished with another configuration (the message names the keys).
      Damaged: finished with this configuration, but its files do not match ``DONE``'s manifest.
    """

    def __init__(self, path: os.PathLike, config: Mapping[str, Any], resume: bool = True,
                 wait: bool = False, overwrite: bool = False, edge_files: Iterable[str] = ()):
        self.path = pathlib.Path(path)
        self.config = dict(config)
        self.hash = config_hash(self.config)
        self.resume = resume
        self.wait = wait
        self.overwrite = overwrite
        self.edge_files = tuple(edge_files)
        self.finished = False
        self.committed = False
        self.aborted = False
        self.staging: pathlib.Path | None = None
        self.run_id = uuid.uuid4().hex
        self._fd: int | None = None
        self._guard = threading.Lock()  # commit, abort and exit exclude each other

    # -- lock --------------------------------------------------------------------------------
    def _open_lock(self) -> int:
        lock = self.path / LOCK
        flags = os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC
        try:
            try:
                fd = os.open(lock, flags | os.O_CREAT | os.O_EXCL, 0o666)
            except FileExistsError:
                fd = os.open(lock, flags)
        except OSError as err:
            if err.errno == errno.ELOOP:  # a symbolic link: never followed, never truncated
                raise _foreign_error(self.path, [LOCK]) from None
            raise RunDirError(f"cannot open the lock file {lock}: {err.strerror}") from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            os.close(fd)
            raise _foreign_error(self.path, [LOCK])
        return fd

    def _lock(self) -> None:
        check_writable(self.path)
        fd = self._open_lock()
        lock = self.path / LOCK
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
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                      "since": time.strftime("%Y-%m-%dT%H:%M:%S")}).encode(), 0)
        except OSError:  # a full disk: the pid is only for the message of a second owner
            pass
        self._fd = fd

    def _unlock(self) -> None:
        # The lock file stays: unlinking it would let a waiter lock a deleted inode while a newcomer
        # locks a fresh file, two owners at once.
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, 0)
            os.close(self._fd)
            self._fd = None

    # -- ownership and recovery --------------------------------------------------------------
    def _refuse_foreign(self) -> None:
        check_owned(self.path, self.edge_files, finished_ok=not self.overwrite)

    def _write_owned(self, entries: Iterable[str]) -> None:
        write_json({"format": OWNED_FORMAT, "writer": "acslwl-jax", "run_id": self.run_id,
                    "entries": sorted(set(entries))}, self.path / OWNED)

    def _unseal(self, done: dict) -> None:
        """Overwrite: name the finished job's files in ``.owned``, then remove ``DONE`` (a kill after
        that leaves an unfinished directory whose files the next owner can still prove are its own)."""
        if not isinstance(done.get("files"), dict):
            raise RunDirError(f"{self.path} holds a finished job of an older version (DONE has no manifest): "
                              "cannot tell its files from others; remove the directory by hand")
        self._write_owned(named_entries(self.path))
        _remove(self.path / DONE)
        _fsync_dir(self.path)

    def _recover(self) -> None:
        """Remove what a killed or failed job left (we hold the lock, DONE is absent, and every entry
        is the engine's: :meth:`_refuse_foreign` passed)."""
        root = self.path
        named = named_entries(root)
        for p in root.glob(STAGING_PREFIX + "*"):
            if _STAGING.fullmatch(p.name):
                _remove(p)
        for name in sorted(named - set(self.edge_files)):
            _remove(root / name)
        for name in os.listdir(root):
            if _TEMPORARY.fullmatch(name) or name == FAILED:
                _remove(root / name)
        _fsync_dir(root)
        for name in (JOURNAL, OWNED):  # last: until here they name what is left
            _remove(root / name)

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
            if isinstance(done.get("files"), dict):  # an older DONE without a manifest cannot be checked
                check_done(self.path)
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
        self._refuse_foreign()  # before anything is created or changed, the lock file included
        self._lock()
        try:
            self._refuse_foreign()  # again under the lock: the authoritative check
            done = read_done(self.path)
            if done is not None and self.overwrite:
                self._unseal(done)
                done = None
            if done is not None:
                self._check_finished(done)
                return self
            self._recover()
            self.staging = self.path / f"{STAGING_PREFIX}{os.getpid()}"
            self.staging.mkdir()
            with _ACTIVE_LOCK:
                _ACTIVE.add(self)
        except BaseException:
            self._unlock()
            raise
        return self

    def commit(self, extra: Mapping[str, Any] | None = None) -> dict:
        """Move the staged files into the directory and write ``DONE`` last.

        ``.owned`` names the entries before they are moved, so a crash before ``DONE`` leaves an
        unfinished directory that the next owner cleans.

        Returns:
          the ``DONE`` record (manifest, configuration and its hash, run id, time).
        """
        with self._guard:
            if self.staging is None or self.committed or self.aborted:
                raise RunDirError(f"{self.path}: nothing staged to commit")
            files = manifest(self.staging)
            entries = sorted(p.name for p in self.staging.iterdir())
            self._write_owned(entries)
            for name in entries:
                target = self.path / name
                if os.path.lexists(target):
                    _remove(target)
                os.replace(self.staging / name, target)
            # The staging directory is empty now: remove it before DONE, so that a kill between the
            # two can never leave a DONE beside a staging directory.
            _remove(self.staging)
            _fsync_dir(self.path)
            record = {"format": DONE_FORMAT, "finished": time.time(), "run_id": self.run_id,
                      "config_hash": self.hash, "config": self.config, "files": files, **(extra or {})}
            write_json(record, self.path / DONE)
            self.committed = True
        _fsync_dir(self.path)
        return record

    def abort(self, reason: str) -> bool:
        """Give the directory up now, from any thread (a signal watcher while the owner computes or
        compiles): the staging directory is removed and ``FAILED`` written (``reason``:
        ``interrupted``); a later :meth:`commit` fails. Returns False when there was nothing to give
        up (committed, finished, or already aborted)."""
        if not self._guard.acquire(timeout=30):
            return False
        try:
            if self.committed or self.staging is None or self.aborted:
                return False
            self.aborted = True
            _remove(self.staging)  # files the owner writes meanwhile: removed by the next owner
            _write_failed(self.path, {"error": "Interrupted", "reason": "interrupted", "message": reason,
                                      "traceback": ""})
            return True
        finally:
            self._guard.release()

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            with self._guard:
                with _ACTIVE_LOCK:
                    _ACTIVE.discard(self)
                if self.staging is not None and not self.committed and not self.aborted:
                    _remove(self.staging)
                    if exc is not None and not isinstance(exc, _NOT_FAILURES):
                        mark_failed(self.path, exc)
        finally:
            self._unlock()


def abort_active(reason: str) -> list[pathlib.Path]:
    """Give up every run directory this process owns now (:meth:`RunDirectory.abort`); safe to call
    from a thread other than the owner's. Returns the directories marked ``FAILED``."""
    with _ACTIVE_LOCK:
        active = list(_ACTIVE)
    return [rd.path for rd in active if rd.abort(reason)]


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
      RunDirError: finished and not ``overwrite``; not writable; in use (RunDirBusy); foreign entries
        (ForeignEntries).
      RunWriteError: an operating-system error while writing (no space left, ...); the directory is
        left unfinished (no ``DONE``).
    """
    try:
        with RunDirectory(path, config, resume=False, wait=wait, overwrite=overwrite) as rd:
            write(rd.staging)
            return rd.commit(extra)
    except OSError as err:
        raise write_error(path, err) from None


def describe_os_error(err: OSError) -> str:
    """``No space left on device (errno 28): /path/file`` (one line)."""
    code = errno.errorcode.get(err.errno, err.errno) if err.errno is not None else None
    text = err.strerror or str(err) or type(err).__name__
    text = text.splitlines()[0] if text else type(err).__name__
    where = f": {err.filename}" if err.filename is not None else ""
    return f"{text}{f' ({code})' if code is not None else ''}{where}"


def write_error(path: os.PathLike, err: OSError) -> RunWriteError:
    """The one-line :class:`RunWriteError` of an operating-system error while a job ran in ``path``."""
    done = "" if read_done(path) is None else " (its DONE is from before this run)"
    return RunWriteError(f"the run in {path} failed: {describe_os_error(err)}; nothing was committed"
                         f"{done}: free space or fix the cause, then run the same command again")


def _write_failed(path: os.PathLike, fields: dict) -> bool:
    with contextlib.suppress(OSError):
        write_json({**fields, "time": time.time(), "pid": os.getpid()}, pathlib.Path(path) / FAILED)
        return True
    return False


def mark_failed(path: os.PathLike, exc: BaseException, reason: str | None = None) -> bool:
    """Write ``DIR/FAILED``: the error of a job that raised (type, message, last traceback lines) and
    its ``reason``: ``interrupted`` (KeyboardInterrupt), ``io`` (an OSError) or ``error``. Returns
    False when the marker could not be written (a full disk)."""
    if reason is None:
        reason = ("interrupted" if isinstance(exc, KeyboardInterrupt) else
                  "io" if isinstance(exc, OSError) else "error")
    tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
    return _write_failed(path, {"error": type(exc).__name__, "reason": reason,
                                "message": str(exc).splitlines()[0] if str(exc) else "",
                                "traceback": "".join(tb[-6:])})


def read_failed(path: os.PathLike) -> dict | None:
    """The ``FAILED`` marker of a run directory (None when there is none)."""
    p = pathlib.Path(path) / FAILED
    if not p.is_file():
        return None
    data = _read_json_record(p)
    if data is None:
        return {"message": "(unreadable FAILED marker)"}
    return data if isinstance(data, dict) else {"message": str(data)}


def _short(value: Any) -> str:
    text = json.dumps(_jsonable(value))
    return text if len(text) <= 40 else text[:37] + "..."
