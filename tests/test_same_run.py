"""scripts/same_run.py: two run directories compared bit for bit (the engine-change check)."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np
import pandas as pd

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _run_dir(path: pathlib.Path, rate: float, cpt: np.ndarray) -> pathlib.Path:
    path.mkdir()
    pd.DataFrame({"seed": np.arange(3), "rate": np.array([0.5, rate, np.nan], np.float32)}).to_parquet(
        path / "seeds.parquet")
    np.savez(path / "cpts.npz", cpt_D=cpt)
    (path / "summary.json").write_text(json.dumps({"n_seeds": 3, "claims": {"1": True}}))
    return path


def _same_run(a, b):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "same_run.py"), str(a), str(b)],
                          capture_output=True, text=True, timeout=60)


def test_same_runs_pass_and_one_ulp_fails(tmp_path):
    cpt = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    a = _run_dir(tmp_path / "a", 0.25, cpt)
    b = _run_dir(tmp_path / "b", 0.25, cpt.copy())
    same = _same_run(a, b)
    assert same.returncode == 0 and same.stdout.strip().endswith("same"), same.stdout + same.stderr
    # One ulp in one cell of one column, and one ulp in one CPT entry: both named, exit 1.
    c = _run_dir(tmp_path / "c", float(np.nextafter(np.float32(0.25), np.float32(1))), cpt)
    cpt2 = cpt.copy()
    cpt2[1, 2] = np.nextafter(cpt2[1, 2], np.float32(2))
    d = _run_dir(tmp_path / "d", 0.25, cpt2)
    diff = _same_run(a, c)
    assert diff.returncode == 1 and "seeds.parquet: column rate differs" in diff.stdout, diff.stdout
    assert "max relative 1.2e-07" in diff.stdout  # one float32 ulp of 0.25, relative
    diff = _same_run(a, d)
    assert diff.returncode == 1 and "cpts: cpt_D differs (max relative" in diff.stdout, diff.stdout


def test_a_streamed_run_is_compared_by_its_shards(tmp_path):
    """A run written in chunks keeps its CPTs in cpts/part-*.npz: read in global seed order, they compare
    equal to the same arrays in one cpts.npz, and one changed entry is named."""
    cpt = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    a = _run_dir(tmp_path / "a", 0.25, cpt)
    b = _run_dir(tmp_path / "b", 0.25, cpt)
    (b / "cpts.npz").unlink()
    (b / "cpts").mkdir()
    np.savez(b / "cpts" / "part-000001.npz", cpt_D=cpt[2:], seed=np.array([2]))
    np.savez(b / "cpts" / "part-000000.npz", cpt_D=cpt[:2], seed=np.array([0, 1]))
    np.savez(a / "cpts.npz", cpt_D=cpt, seed=np.arange(3))
    assert _same_run(a, b).returncode == 0
    np.savez(b / "cpts" / "part-000001.npz", cpt_D=cpt[2:] + 1.0, seed=np.array([2]))
    diff = _same_run(a, b)
    assert diff.returncode == 1 and "cpts: cpt_D differs" in diff.stdout
