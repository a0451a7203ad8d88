"""The data dictionary: every written column is described (with a unit), the parquet files carry it,
and docs/outputs.md is generated from it."""

import pathlib

import pandas as pd
import pyarrow.parquet as pq
import pytest

from acslwl_jax.output import schema, store, tables

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("table", "columns"), [("seeds", tables.SEED_COLUMNS), ("steps", tables.STEP_COLUMNS)])
def test_every_column_is_described(table, columns):
    undescribed = [c for c in columns if c not in schema.TABLES[table]]
    assert not undescribed, f"add descriptions to acslwl_jax/output/schema.py for {table}: {undescribed}"
    for c in columns:
        desc, unit = schema.describe(table, c)
        assert len(desc) > 10 and unit, c
    stale = [c for c in schema.TABLES[table] if c not in columns]
    assert not stale, f"schema.py describes columns {table}.parquet no longer has: {stale}"


def test_parquet_schema_carries_the_dictionary(tmp_path):
    df = pd.DataFrame({"seed": [0, 1], "epoch": [0, 0], "bumps": [3, 4]})
    store.write_parquet(df, tmp_path / "seeds.parquet", table="seeds")
    s = pq.read_schema(tmp_path / "seeds.parquet")
    assert s.metadata[schema.VERSION_KEY] == schema.SCHEMA_VERSION.encode()
    assert s.field("bumps").metadata[b"unit"] == b"count"
    d = schema.read_dictionary(tmp_path / "seeds.parquet")
    assert d["__schema__"] == {"version": schema.SCHEMA_VERSION, "table": "seeds"}
    assert d["seed"]["description"].startswith("global seed index")
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "seeds.parquet"), df)


def test_an_undescribed_column_cannot_be_written(tmp_path):
    df = pd.DataFrame({"seed": [0], "mystery": [1.0]})
    with pytest.raises(schema.UndescribedColumn, match="'mystery' of seeds.parquet has no description"):
        store.write_parquet(df, tmp_path / "seeds.parquet", table="seeds")
    assert not (tmp_path / "seeds.parquet").exists()


def test_empty_steps_table_is_written_with_the_dictionary(tmp_path):
    store.write_parquet(pd.DataFrame(columns=tables.STEP_COLUMNS), tmp_path / "steps.parquet", table="steps")
    assert pq.read_schema(tmp_path / "steps.parquet").field("ip_hv").metadata[b"unit"] == b"probability"


def test_docs_outputs_md_is_generated():
    assert (ROOT / "docs" / "outputs.md").read_text() == schema.render_outputs_doc(), \
        "docs/outputs.md is out of date: run python3 scripts/gen_output_docs.py"
    text = schema.render_outputs_doc()
    for c in tables.SEED_COLUMNS + tables.STEP_COLUMNS:
        assert f"| `{c}` |" in text


def test_every_summary_key_is_documented():
    """summarise_run's keys (on a synthetic run with a control) are all in schema.SUMMARY_DOCS, hence in
    docs/outputs.md."""
    import numpy as np
    from test_claims import summary_frame

    seeds = summary_frame(n=40, n_epochs=3)
    n = seeds.seed.nunique()
    rng = np.random.default_rng(0)
    hv = rng.uniform(size=(n, 5, 11, 2, 2))
    bt = rng.dirichlet([1, 1], size=(n, 2, 5, 11, 2)).transpose(0, 5, 1, 2, 3, 4)
    structure = np.zeros((n, 4), bool)
    structure[: n // 2, [0, 2]] = True
    control = seeds[seeds.epoch == 0].reset_index(drop=True)
    summary = tables.summarise_run(seeds, hv, bt, structure, None, control)
    documented = set(schema.SUMMARY_DOCS) | set(schema.SUMMARY_OPTIONAL_DOCS)
    assert not set(summary) - documented, f"document in schema.SUMMARY_DOCS: {set(summary) - documented}"
    text = schema.render_outputs_doc()
    for key in documented:
        assert f"| `{key}` |" in text


def test_every_aggregate_column_is_documented(tmp_path):
    from test_aggregate import make_job, seeds_frame

    from acslwl_jax.output import aggregate

    for a in (0.01, 0.1):
        make_job(tmp_path / f"a={a}", overrides=[f"surprise.alpha={a}"], seeds=seeds_frame())
    df = aggregate.aggregate_table(tmp_path)
    undocumented = [c for c in df.columns if schema.aggregate_pattern(c) is None]
    assert not undocumented, f"document in schema.AGGREGATE_COLUMN_DOCS: {undocumented}"
    assert schema.aggregate_pattern("rate_related_D+BT_lo") == "rate_NAME_lo"
    assert schema.aggregate_pattern("claim3_verdict") == "claim<id>_verdict"
    assert schema.aggregate_pattern("surprise.alpha") == "<group>.<key>"
    assert schema.aggregate_pattern("mystery") is None
    text = schema.render_outputs_doc()
    for pattern in schema.AGGREGATE_COLUMN_DOCS:
        assert f"| `{pattern}` |" in text


def test_every_cpt_array_is_documented_with_its_axes():
    from acslwl_jax import api
    from acslwl_jax.output import stream

    assert set(schema.CPT_DOCS) == set(api.CPT_KEYS) | set(stream.CPT_KEYS_K) | set(stream.CPT_KEYS_TWO)
    text = schema.render_outputs_doc()
    assert "| `hv` | (seed, D, HA, BT, TVF) |" in text
    assert "| `cpt_BT` | (seed, BT_next, BT, SF, SA, HV) |" in text
