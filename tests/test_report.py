"""Docs generated from runs (acslwl_jax/output/report.py): README's "What the default run shows" is
exactly what scripts/readme_results.py writes from the recorded run's summary; the generated-block
replacement keeps the prose; a finished run is not run again, a damaged one is refused."""

import copy
import importlib.util
import json
import pathlib
import sys

import pytest

from acslwl_jax.output import report, store

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


readme_results = _script("readme_results")
RECORD = json.loads(readme_results.RECORD.read_text())


def test_readme_section_equals_what_the_generator_writes_from_the_record():
    text = README.read_text()
    assert report.read_block(text, readme_results.BLOCK) == readme_results.section(RECORD)
    assert report.replace_blocks(text, {readme_results.BLOCK: readme_results.section(RECORD)}) == text


def test_the_record_is_a_default_run_scored_on_the_final_model():
    assert RECORD["n_seeds"] == 1024 and len(RECORD["claims"]) == len(RECORD["claims_first"]) == 8
    assert {c["after"] for c in RECORD["claims"]} == {"final"}
    assert {c["after"] for c in RECORD["claims_first"]} == {"first"}
    body = report.read_block(README.read_text(), readme_results.BLOCK)
    assert "acslwl-run experiment.n_seeds=1024 output.dir=outputs/readme_default\n" in body
    assert "python scripts/readme_results.py --seeds 1024\n" in body


def test_check_fails_when_the_readme_is_edited_by_hand(tmp_path):
    copy_ = tmp_path / "README.md"
    copy_.write_text(README.read_text())
    assert readme_results.main(["--check", "--readme", str(copy_)]) == 0
    c6 = next(c for c in RECORD["claims"] if c["id"] == 6)
    edited = README.read_text().replace(report.claim_stat(c6), "-7.22 [-7.31, -7.14] (n=1024)", 1)
    assert edited != README.read_text()
    copy_.write_text(edited)
    assert readme_results.main(["--check", "--readme", str(copy_)]) == 1
    assert readme_results.main(["--summary", str(readme_results.RECORD), "--readme", str(copy_)]) == 0
    assert copy_.read_text() == README.read_text()


def test_section_reads_every_verdict_from_the_summary():
    s = copy.deepcopy(RECORD)
    for c in s["claims"]:
        c["verdict"] = "holds" if c["id"] == 4 else "fails"
    for c in s["claims_first"]:
        c["verdict"] = "undetermined"
    for c in s["claims_last"]:
        c["verdict"] = "holds" if c["id"] in (6, 7) else "fails"
    s["learning_curve"]["epochs"][2]["bumps"]["mean"] = 123.456
    body = readme_results.section(s)
    rows = [ln for ln in body.splitlines() if ln.startswith("| (")]
    assert len(rows) == 8
    cells = [[x.strip() for x in r.split(" | ")] for r in rows]
    assert [c[1] for c in cells] == ["**holds**" if i == 4 else "**fails**" for i in range(8)]
    assert {c[3] for c in cells} == {"**undetermined**"}
    assert [c[5] for c in cells] == ["**holds**" if i in (6, 7) else "**fails**" for i in range(8)]
    assert "Final model: 1 of 8 hold; first HV epoch: 0 of 8; last epoch: 2 of 8." in body.replace("\n", " ")
    assert "| 2 | 123.46 [" in body


def test_replace_blocks_keeps_the_prose_and_other_blocks():
    text = ("intro\n<!-- BEGIN GENERATED: a -->\nold a\n<!-- END GENERATED: a -->\nmiddle\n"
            "<!-- BEGIN GENERATED: b -->\nold b\n<!-- END GENERATED: b -->\noutro\n")
    new = report.replace_blocks(text, {"a": "new a\n\n", "c": "appended"})
    assert new.startswith("intro\n<!-- BEGIN GENERATED: a -->\nnew a\n<!-- END GENERATED: a -->\nmiddle\n")
    assert "<!-- BEGIN GENERATED: b -->\nold b\n<!-- END GENERATED: b -->\noutro\n" in new
    assert new.endswith("\n<!-- BEGIN GENERATED: c -->\nappended\n<!-- END GENERATED: c -->\n")
    assert report.replace_blocks(new, {"a": "new a", "c": "appended"}) == new  # idempotent
    assert report.read_block(new, "b") == "old b\n" and report.read_block(new, "z") is None


def test_write_blocks_creates_a_missing_doc(tmp_path):
    doc = report.write_blocks(tmp_path / "sub" / "doc.md", {"t": "| a |\n|---|\n| 1 |"}, title="# Title\n")
    assert doc.read_text() == "# Title\n\n<!-- BEGIN GENERATED: t -->\n| a |\n|---|\n| 1 |\n<!-- END GENERATED: t -->\n"


def test_a_finished_run_is_kept_and_a_damaged_one_refused(tmp_path, monkeypatch):
    out = tmp_path / "run"
    store.save_directory(out, {"experiment": {"n_seeds": 2}},
                         lambda staging: store.write_json({"n_seeds": 2}, pathlib.Path(staging) / "summary.json"))
    calls = []
    monkeypatch.setattr(report.subprocess, "run", lambda *a, **k: calls.append(a))
    lines = []
    assert report.ensure_run(out, ["experiment.n_seeds=2"], log=lines.append) is False
    assert not calls and lines == [f"{out.resolve()}: finished run kept"]
    (out / "summary.json").write_text('{"n_seeds": 3}')
    with pytest.raises(store.Damaged, match="summary.json"):
        report.ensure_run(out, ["experiment.n_seeds=2"])
    assert not calls


def test_an_unfinished_run_goes_to_the_cli(tmp_path, monkeypatch):
    seen = {}

    class Proc:
        returncode, stderr = 2, "experiment.n_seeds must be >= 1"

    def fake(args, **kw):
        seen.update(args=args, **kw)
        return Proc()

    monkeypatch.setattr(report.subprocess, "run", fake)
    with pytest.raises(report.RunFailed, match="n_seeds must be"):
        report.ensure_run(tmp_path / "new", ["experiment.n_seeds=0"])
    assert seen["args"][1:] == ["-m", "acslwl_jax.cli", "experiment.n_seeds=0", "output.progress=false",
                                f"output.dir={(tmp_path / 'new').resolve()}"]
    assert str(report.PACKAGE_ROOT) in seen["env"]["PYTHONPATH"].split(":")


def test_command_text_quotes_lists():
    assert report.command_text(["a=1", "b=[x,y]"], "out/d") == 'acslwl-run a=1 "b=[x,y]" output.dir=out/d'


def test_difference_lines_format_the_chosen_rows_of_a_comparison():
    import pandas as pd

    from acslwl_jax.output import report

    df = pd.DataFrame([
        {"a_label": "one", "b_label": "two", "metric": "bumps, epoch 9", "diff": -0.32, "diff_lo": -2.73,
         "diff_hi": 2.09, "p_holm": 1.0},
        {"a_label": "one", "b_label": "two", "metric": "reached, epoch 9", "diff": 0.002, "diff_lo": -0.0176,
         "diff_hi": 0.0216, "p_holm": 0.48},
        {"a_label": "one", "b_label": "two", "metric": "detected, epoch 0", "diff": 0.0, "diff_lo": 0.0,
         "diff_hi": 0.0, "p_holm": 1.0},
    ])
    lines = report.difference_lines(df, ("bumps, epoch 9", "reached, epoch 9"))
    assert lines == ["- `two` - `one`, bumps, epoch 9: -0.32 [-2.73, +2.09] (Holm p = 1)",
                     "- `two` - `one`, reached, epoch 9: +0.20 pp [-1.76, +2.16] (Holm p = 0.48)"]
