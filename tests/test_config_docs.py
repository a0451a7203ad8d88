"""docs/configuration.md is generated from the schema, covers every key, and its ranges are true."""

import dataclasses
import pathlib
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir

import acslwl_jax
import acslwl_jax.cli  # noqa: F401  (registers the config schema)
from acslwl_jax import config_docs
from acslwl_jax.config import ConfigError, load_config

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONF = pathlib.Path(acslwl_jax.__file__).parent / "conf"


gen = config_docs
KEYS = gen.schema_keys()
VALIDATED = [k for k in KEYS if k in gen.ALLOWED and gen.ALLOWED[k].checked == "validator"]
SCHEMA_ONLY = [k for k in KEYS if k in gen.ALLOWED and gen.ALLOWED[k].checked == "schema"]


def test_committed_file_is_the_generator_output():
    assert (ROOT / "docs" / "configuration.md").read_text() == gen.render(), \
        "docs/configuration.md is out of date: run python3 scripts/gen_config_docs.py"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "gen_config_docs.py"), "--check"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_every_schema_key_is_documented_once():
    text = (ROOT / "docs" / "configuration.md").read_text()
    assert set(gen.ALLOWED) == set(KEYS), "ALLOWED must have exactly one entry per schema key"
    docs = gen.field_docs()
    assert list(docs) == KEYS  # the source parse finds every dataclass field, in order
    for key in KEYS:
        assert text.count(f"| `{key}` |") == 1, key
        assert docs[key]["comment"] or gen.MEANINGS.get(key), f"{key} has no meaning"
    for group, _ in gen.groups():
        assert f"## `{group}`" in text


def test_hand_written_meanings_only_fill_missing_comments():
    docs = gen.field_docs()
    for key in gen.MEANINGS:
        assert key in docs and docs[key]["comment"] == "", \
            f"{key} has a comment in config.py; drop it from MEANINGS"


def test_defaults_in_the_doc_are_the_dataclass_defaults():
    docs = gen.field_docs()
    for group, cls in gen.groups():
        for f in dataclasses.fields(cls):
            assert docs[f"{group}.{f.name}"]["default"] == getattr(cls(), f.name)


def test_choices_are_the_validators():
    from acslwl_jax import config

    text = gen.ALLOWED["surprise.test"].text
    assert all(f"`{v}`" in text for v in config.TEST_MODES)
    assert gen.ALLOWED["env.kind"].good == tuple(config.ENV_KINDS)


def _context(entry):
    return dict(entry.context)


@pytest.mark.parametrize("key", VALIDATED)
def test_documented_range_matches_the_validator(key):
    entry = gen.ALLOWED[key]
    assert entry.bad, f"{key}: give at least one out-of-range value"
    for value in entry.bad:
        with pytest.raises(ConfigError) as err:
            load_config(overrides={**_context(entry), key: value})
        assert err.value.key == key or err.value.key.startswith(key + "["), (key, value, err.value)
    for value in entry.good:
        load_config(overrides={**_context(entry), key: value})


@pytest.mark.parametrize("key", SCHEMA_ONLY)
def test_schema_checked_keys(key):
    entry = gen.ALLOWED[key]
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        for value in entry.bad:
            with pytest.raises(Exception, match=key.split(".")[-1]):
                compose("config", overrides=[f"{key}={value}"])
        for value in entry.good:
            text = gen.fmt(value)
            load_config(compose("config", overrides=[f"{key}={text}"]))


def test_fmt_writes_yaml_values():
    assert gen.fmt(None) == "null" and gen.fmt(True) == "true"
    assert gen.fmt([4.5, 1.5]) == "[4.5, 1.5]" and gen.fmt(1e-12) == "1e-12"
