"""Storage: atomic writes of the files of a run directory (parquet, JSON, npz, bytes).

Every file is written to a temporary file in its directory and renamed into place, so a crash leaves
either the old file or the new one, never half a file.
"""

from __future__ import annotations

import io
import json
import math
import os
import pathlib
import tempfile

import numpy as np
import pandas as pd


def atomic_write_bytes(path: os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same directory and a rename, so a crash
    leaves either the old file or the new one, never half a file."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_parquet(df: pd.DataFrame, path: os.PathLike) -> None:
    """Atomic parquet write."""
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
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
