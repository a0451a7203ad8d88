"""docs/operating-region.md and its generator (scripts/operating_region.py, issue #15)."""

import importlib.util
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_pareto_front_keeps_the_trials_no_other_dominates():
    mod = _load("operating_region")

    def trial(i, held, margin, false_detection):
        return {"trial": i, "values": {"claims_held": held, "detour_margin": margin,
                                       "false_detection": false_detection}}

    trials = [trial(0, 3, -1.0, 0.86), trial(1, 4, 0.7, 0.86), trial(2, 3, 0.6, 0.03), trial(3, 1, -1.0, 0.0),
              trial(4, 1, -1.0, 0.03), trial(5, 3, 0.6, 0.03)]
    # 0 is dominated by 1 (more claims, larger margin, same false detection); 4 by 3; 2 and 5 tie (kept)
    assert [t["trial"] for t in mod.pareto_front(trials)] == [1, 2, 3, 5]


def test_detouring_needs_claims_6_and_7():
    mod = _load("operating_region")
    assert mod.detours([{"id": 6, "verdict": "holds"}, {"id": 7, "verdict": "holds"}])
    assert not mod.detours([{"id": 6, "verdict": "holds"}, {"id": 7, "verdict": "fails"}])


def test_doc_states_the_confirmation_once():
    text = (ROOT / "docs" / "operating-region.md").read_text()
    lines = [ln for ln in text.splitlines() if ln.startswith("confirmed:")]
    assert len(lines) == 1 and re.fullmatch(r"confirmed: [0-8] of 8 claims hold", lines[0]), lines
    assert "+variant=detour" in text and "experiment.seed=1" in text


def test_detour_variant_exists_and_comments_every_key():
    path = ROOT / "acslwl_jax" / "conf" / "variant" / "detour.yaml"
    text = path.read_text()
    assert text.startswith("# @package _global_")
    import yaml

    data = yaml.safe_load(text)
    keys = [f"{g}.{k}" for g, sub in data.items() for k in sub]
    assert keys
    for key in keys:  # every key that differs from SPEC carries a comment on its line
        leaf = key.split(".")[1]
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(f"{leaf}:"))
        assert "#" in line, f"{key} has no comment"


def test_phase_diagram_rows_read_the_runs_own_summary(tmp_path):
    mod = _load("phase_diagram")
    from acslwl_jax.output import store

    summary = {"n_seeds": 8, "claims": [{"id": 1, "verdict": "holds"}, {"id": 2, "verdict": "fails"}],
               "structure_sets": {"D+BT": {"rate": 0.5, "lo": 0.2, "hi": 0.8}},
               "before": {"reached": {"rate": 0.0, "lo": 0.0, "hi": 0.3}}, "after": {}}
    run = mod.point_dir(tmp_path, 0.2, 0.65)
    store.save_directory(run, {"agent": {"p": 0.2}}, lambda d: store.write_json(summary, d / "summary.json"))
    row = mod.point_row(tmp_path, 0.2, 0.65)
    assert row["claims_held"] == 1 and row["held_ids"] == "1" and row["d_bt_share"] == 0.5
    assert row["reach_before"] == 0.0 and row["reach_after"] is None
    assert mod.point_row(tmp_path, 0.4, 0.65) is None
    unfinished = mod.point_dir(tmp_path, 0.8, 0.65)  # a summary without DONE is not a finished point
    unfinished.mkdir()
    (unfinished / "summary.json").write_text('{"n_seeds": 8}')
    assert mod.point_row(tmp_path, 0.8, 0.65) is None
