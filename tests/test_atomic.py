"""Atomic writes: a crash between the temporary write and the rename keeps the previous file."""

import json
import os

import numpy as np
import pandas as pd
import pytest

from acslwl_jax.output import aggregate, plots, store


class Crash(RuntimeError):
    pass


def _boom(*args, **kwargs):
    raise Crash("killed between the temporary write and the rename")


def _leftovers(directory):
    return sorted(p.name for p in directory.iterdir() if p.name.endswith(".tmp"))


WRITERS = {
    "bytes": (lambda p: store.atomic_write_bytes(p, b"new contents"), "out.bin"),
    "parquet": (lambda p: store.write_parquet(pd.DataFrame({"a": [9, 9]}), p), "t.parquet"),
    "json": (lambda p: store.write_json({"new": True}, p), "s.json"),
    "npz": (lambda p: store.write_npz(p, x=np.ones(3)), "c.npz"),
}


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_crash_before_rename_keeps_the_previous_file(kind, tmp_path, monkeypatch):
    write, name = WRITERS[kind]
    path = tmp_path / name
    write(path)  # a first, complete version
    before = path.read_bytes()
    monkeypatch.setattr(os, "replace", _boom)
    with pytest.raises(Crash):
        write(path)
    assert path.read_bytes() == before
    assert _leftovers(tmp_path) == []


def test_crash_of_a_first_write_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "replace", _boom)
    with pytest.raises(Crash):
        store.write_json({"a": 1}, tmp_path / "run.json")
    assert list(tmp_path.iterdir()) == []


def test_interrupt_during_the_write_keeps_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "DONE"
    store.atomic_write_bytes(path, b"old")
    real_fdopen = os.fdopen

    class Interrupted:
        def __init__(self, fd, mode):
            self.fh = real_fdopen(fd, mode)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, data):
            self.fh.write(data[:2])
            raise KeyboardInterrupt

    monkeypatch.setattr(os, "fdopen", Interrupted)
    with pytest.raises(KeyboardInterrupt):
        store.atomic_write_bytes(path, b"new contents")
    assert path.read_bytes() == b"old"
    assert _leftovers(tmp_path) == []


def test_a_successful_write_replaces_the_file(tmp_path):
    path = tmp_path / "summary.json"
    store.write_json({"v": 1}, path)
    store.write_json({"v": 2, "nan": float("nan")}, path)
    assert json.loads(path.read_text()) == {"v": 2, "nan": None}
    assert _leftovers(tmp_path) == []


def test_figure_png_is_written_atomically(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    path = tmp_path / "figures" / "f.png"
    plots.save_png(Figure(figsize=(2, 2)), path)
    before = path.read_bytes()
    assert before.startswith(b"\x89PNG")
    monkeypatch.setattr(os, "replace", _boom)
    fig = Figure(figsize=(3, 3))
    fig.add_subplot().plot([0, 1], [1, 0])
    with pytest.raises(Crash):
        plots.save_png(fig, path)
    assert path.read_bytes() == before and _leftovers(path.parent) == []


def make_job(path, overrides):
    """A finished job directory with a minimal seeds table."""
    path.mkdir(parents=True)
    pd.DataFrame({c: [False, True] for c in aggregate.REQUIRED_SEED_COLUMNS} | {
        "seed": [0, 1], "epoch": [0, 0], "steps": [10, 12], "bumps": [1, 2],
        "right_share": [0.5, 0.25], "related_set": ["BT", "none"],
        "structure_set": ["BT", "none"]}).to_parquet(path / "seeds.parquet")
    (path / "run.json").write_text(json.dumps({"overrides": overrides, "config": {"x": overrides}}))
    (path / "DONE").write_text(json.dumps({"files": store.manifest(path)}))


def test_aggregate_table_survives_a_crashed_rewrite(tmp_path, monkeypatch):
    make_job(tmp_path / "sweep" / "a=1", overrides=["x.a=1"])
    out = tmp_path / "sweep" / "aggregate.parquet"
    first = aggregate.aggregate_directory(tmp_path / "sweep", figures=False)
    before = out.read_bytes()
    make_job(tmp_path / "sweep" / "a=2", overrides=["x.a=2"])
    monkeypatch.setattr(os, "replace", _boom)
    with pytest.raises(aggregate.AggregateError, match="cannot write"):
        aggregate.aggregate_directory(tmp_path / "sweep", figures=False)
    assert out.read_bytes() == before
    assert len(pd.read_parquet(out)) == len(first)
    assert _leftovers(out.parent) == []
