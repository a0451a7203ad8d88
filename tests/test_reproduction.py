"""scripts/reproduction.py in its --tiny mode: the generated tables and where their numbers come from.

One tiny study (three configurations of six seeds, into a temporary directory) is shared by the
tests of this module. The faithful configuration's run is compared with a plain
``python -m acslwl_jax.cli`` run of the same tiny configuration: the same seeds table, and the
numbers in the generated document are the CLI's.
"""

import importlib.util
import json
import os
import pathlib
import re
import subprocess
import sys

import pandas as pd
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "reproduction.py"


def _module():
    spec = importlib.util.spec_from_file_location("reproduction", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["reproduction"] = mod
    spec.loader.exec_module(mod)
    return mod


repro = _module()


def _env():
    env = dict(os.environ)
    cache = env.get("ACSLWL_TEST_CACHE", str(pathlib.Path.home() / ".cache" / "acslwl-jax-tests"))
    env.setdefault("ACSLWL_REPRO_CACHE", cache)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", cache)
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    return env


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("repro")
    doc, assets, runs = tmp / "reproduction.md", tmp / "assets", tmp / "runs"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--tiny", "--out", str(runs), "--doc",
                           str(doc), "--assets", str(assets), "--no-figures"], cwd=tmp, env=_env(),
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return {"doc": doc.read_text(), "assets": assets, "runs": runs, "tmp": tmp}


def _block(text: str, name: str) -> str:
    m = re.search(rf"<!-- BEGIN GENERATED: {name} -->\n(.*?)<!-- END GENERATED: {name} -->", text,
                  re.S)
    assert m, f"block {name} missing"
    return m.group(1)


def _table(block: str) -> tuple[list[str], list[list[str]]]:
    lines = [ln for ln in block.strip().splitlines() if ln.startswith("|")]
    split = lambda ln: [c.strip() for c in re.split(r"(?<!\\)\|", ln)[1:-1]]  # noqa: E731
    assert set(lines[1].replace("|", "")) == {"-"}
    return split(lines[0]), [split(ln) for ln in lines[2:]]


TINY_CONFIGS = [s.name for s in repro.CONFIGS if s.tiny]


def test_tiny_study_has_the_documented_configurations():
    assert TINY_CONFIGS == ["faithful", "learned", "clip"]
    faithful = repro.CONFIGS[0]
    assert faithful.name == "faithful" and faithful.overrides == ()


def test_every_block_is_a_table_with_the_documented_columns(study):
    doc = study["doc"]
    header, rows = _table(_block(doc, "verdicts"))
    assert header == ["claim"] + [f"`{n}`" for n in TINY_CONFIGS]
    assert [r[0].split(")")[0] + ")" for r in rows] == [f"({c})" for c in range(8)]
    assert all(re.match(r"\*\*(holds|fails|undetermined)\*\*", cell) for r in rows for cell in r[1:])
    # the verdicts are the runs' own (summary.json["claims"]), not recomputed by the script
    for i, name in enumerate(TINY_CONFIGS):
        own = json.loads((study["runs"] / name / "summary.json").read_text())["claims"]
        assert [f"**{c['verdict']}**" for c in own] == [r[1 + i].split(":")[0] for r in rows]
    assert not hasattr(repro, "verdicts") and not hasattr(repro, "CLAIMS")

    header, rows = _table(_block(doc, "configs"))
    assert header == ["configuration", "what differs from SPEC", "seeds", "epochs", "wall (s)",
                      "command"]
    assert [r[0] for r in rows] == [f"`{n}`" for n in TINY_CONFIGS]
    assert all(r[-1].startswith("`acslwl-run ") for r in rows)

    header, rows = _table(_block(doc, "hv-table"))
    assert header[:3] == ["BT_t", "D_t", "paper"] and len(rows) == 11  # 10 cells + distance row
    assert [r[2] for r in rows[:10]] == [f"{repro.PAPER_HV[bt][d]:.3f}" for bt in (0, 1) for d in range(5)]
    assert rows[10][:2] == ["all", "mean abs diff"]

    header, rows = _table(_block(doc, "bt-table"))
    assert header[:3] == ["HV", "BT_t", "paper P(BT'=1)"] and len(rows) == 6

    header, rows = _table(_block(doc, "detection"))
    assert header[:4] == ["configuration", "detected in epoch 0", "no-fence control: detected", "HV added"]
    assert len(rows) == len(TINY_CONFIGS)

    header, rows = _table(_block(doc, "single-step"))
    assert header[-1] == "can reject at alpha=0.05"
    # From BT_t = 1 no single observation can reject (L in {0.5, 0.6, 0.65}).
    assert [r[-1] for r in rows if "BT_t=1" in r[0]] == ["no", "no", "no"]

    header, rows = _table(_block(doc, "bt-before"))
    assert rows[0][2] == "0.9536" and rows[1][1] == "0.673" and rows[1][2] == "0.5773"

    for name in ("faithful", "learned"):
        header, rows = _table(_block(doc, f"before-after-{name}"))
        assert header == ["quantity", "before (epoch 0)", "after (final model)",
                          "paired Δ (final)", "Wilcoxon p, after < before", "seeds with a drop (final)",
                          "first HV epoch", "paired Δ (first)"]
        assert rows[-1][0] == "target reached"
    for name in ("summary-all", "positions", "side-step", "d-rejections", "meta", "convergence",
                 "claim-measures"):
        _block(doc, name)


def test_csv_assets(study):
    claims = pd.read_csv(study["assets"] / "claims.csv")
    assert list(claims.columns) == ["configuration", "claim", "quantity", "window", "kind", "value",
                                    "lo", "hi", "n", "sem", "k"]
    assert set(claims.configuration) == set(TINY_CONFIGS)
    assert set(claims.claim) <= {1, 2, 3, 4, 5, 6, 7} and {1, 2, 5, 6, 7} <= set(claims.claim)
    hv = pd.read_csv(study["assets"] / "hv_table.csv")
    assert {"configuration", "BT_t", "D_t", "paper", "mean", "q05", "q95"} <= set(hv.columns)


def test_faithful_numbers_come_from_the_cli_code_path(study):
    """A plain CLI run of the same tiny configuration gives the same seeds table and summary."""
    out = study["tmp"] / "cli"
    spec = repro.CONFIGS[0]
    proc = subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *repro.TINY_SIZE,
                           *spec.overrides, "output.progress=false", f"output.dir={out}",
                           f"hydra.run.dir={out}"], cwd=study["tmp"], env=_env(),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    mine = pd.read_parquet(study["runs"] / "faithful" / "seeds.parquet")
    cli = pd.read_parquet(out / "seeds.parquet")
    pd.testing.assert_frame_equal(mine, cli)
    summary = json.loads((out / "summary.json").read_text())
    det = summary["detection_rate_epoch0"]
    cell = f"{100 * det['rate']:.1f}% [{100 * det['lo']:.1f}, {100 * det['hi']:.1f}] " \
           f"({det['k']}/{det['n']})"
    header, rows = _table(_block(study["doc"], "detection"))
    assert cell == rows[0][1]
    header, rows = _table(_block(study["doc"], "verdicts"))
    c1, f1 = summary["claims"][1], summary["claims_first"][1]
    assert (c1["after"], f1["after"]) == ("final", "first")
    assert rows[1][1] == (f"**{c1['verdict']}**: {c1['statistic']:.3g} [{c1['lo']:.3g}, {c1['hi']:.3g}] "
                          f"(n={c1['n']}); first: {f1['verdict']}")
    run = json.loads((study["runs"] / "faithful" / "run.json").read_text())
    assert all(o in run["overrides"] for o in repro.TINY_SIZE)
