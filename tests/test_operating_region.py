"""docs/operating-region.md and its generator (scripts/operating_region.py, issue #15)."""

import importlib.util
import pathlib
import re

import numpy as np
import pytest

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


@pytest.mark.parametrize("name", ["detour_tied", "detour_tpe", "detour_refit"])
def test_detour_variants_comment_every_key(name):
    path = ROOT / "acslwl_jax" / "conf" / "variant" / f"{name}.yaml"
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


def test_variant_detour_names_the_confirmed_learner():
    """+variant=detour composes to the confirmed learner (detour_tied), key for key."""
    from omegaconf import OmegaConf

    from acslwl_jax import api

    a, b = (OmegaConf.to_container(api.compose([f"+variant={v}"]), resolve=True) for v in ("detour", "detour_tied"))
    assert a == b and a["agent"]["horizon"] == 5 and a["em"]["tying"] == "hierarchical"


def test_phase_diagram_rows_read_the_runs_own_summary(tmp_path):
    mod = _load("phase_diagram")
    from acslwl_jax.output import store

    curve = {"epochs": [{"bumps": {"mean": 14.0}, "reached": {"rate": 0.0, "lo": 0.0, "hi": 0.3}},
                        {"bumps": {"mean": 9.0}, "reached": {"rate": 0.5, "lo": 0.2, "hi": 0.8}}]}
    summary = {"n_seeds": 8, "learning_curve": curve, "structure_sets": {"D+BT": {"rate": 0.5, "lo": 0.2, "hi": 0.8}},
               "claims": [{"id": 1, "verdict": "holds"}, {"id": 6, "verdict": "holds", "statistic": -5.0, "lo": -6.0,
                                                         "hi": -4.0}, {"id": 7, "verdict": "holds"}],
               "claims_last": [{"id": 6, "verdict": "fails"}, {"id": 7, "verdict": "holds"}]}
    x, y = ("agent.horizon", "5"), ("em.tying", "shared")
    run = mod.point_dir(tmp_path, x, y)
    assert run.name == "horizon5_tyingshared"

    def write(d):
        store.write_json(summary, d / "summary.json")
        store.write_json({"wall_time_s": 12.5, "git_revision": "abc"}, d / "run.json")

    store.save_directory(run, {"agent": {"horizon": 5}}, write)
    row = mod.point_row(tmp_path, x, y)
    assert row["agent.horizon"] == "5" and row["em.tying"] == "shared"
    assert row["claims_held"] == 3 and row["held_ids"] == "1,6,7" and row["held_ids_last"] == "7"
    assert not row["learns_to_detour"]  # claim 6 fails at the last epoch: not learning to detour
    assert (row["reach_before"], row["reach_last"], row["bumps_last"], row["claim6_diff"]) == (0.0, 0.5, 9.0, -5.0)
    assert row["d_bt_share"] == 0.5 and row["wall_s"] == 12.5
    assert mod.point_row(tmp_path, x, ("em.tying", "none")) is None
    unfinished = mod.point_dir(tmp_path, ("agent.horizon", "1"), y)  # a summary without DONE is not finished
    unfinished.mkdir()
    (unfinished / "summary.json").write_text('{"n_seeds": 8}')
    assert mod.point_row(tmp_path, ("agent.horizon", "1"), y) is None
    assert mod.axis("em.tying=none,shared") == ("em.tying", ["none", "shared"])


def test_testbed_patch_section_compares_each_patch_run_with_the_fence_run():
    import pandas as pd

    mod = _load("testbed_patch")
    df = pd.DataFrame([
        {"run": "fence", "seeds": 100, "detected_epoch0": "x", "hv_added": "x", "final_structures": "x",
         "claims_held": "1", "no_fence_detection": "x", "no_fence_related": "x", "command": "acslwl-run a",
         "_nf_k": 80, "_n": 100, "_dbt_k": 90, "_d_k": 0},
        {"run": "fence_patch", "seeds": 100, "detected_epoch0": "x", "hv_added": "x", "final_structures": "x",
         "claims_held": "1", "no_fence_detection": "x", "no_fence_related": "x", "command": "acslwl-run b",
         "_nf_k": 20, "_n": 100, "_dbt_k": 90, "_d_k": 7}])
    text = mod.section(df, 100)
    assert "acslwl-run a" in text and "acslwl-run b" in text and "_nf_k" not in text
    line = next(ln for ln in text.splitlines() if ln.startswith("- `fence_patch` - `fence`"))
    assert "no-fence detection -60.0 pp" in line and "{D, BT} +0.0 pp" in line and "7 of 100 seeds" in line


def test_testbed_card_shares_and_the_value_table():
    """scripts/testbed_card.py: each value's share of a fit's active mass, and the section's tables."""
    import pandas as pd

    mod = _load("testbed_card")
    hv_values = np.zeros((3, 5, 11, 2, 2, 2))
    visits = np.zeros((3, 5, 11, 2, 2))
    hv_values[0, 1, :, 1, :, 1] = 0.9  # seed 0: value 2 only, at the visited (D=1, BT=1)
    visits[0, 1, 0, 1, 0] = 5.0
    hv_values[1, ..., 0], hv_values[1, ..., 1] = 0.3, 0.1  # seed 1: value 1 three times value 2
    visits[1, 2, 3, 0, 1] = 2.0
    shares = mod.value_shares({"hv_values": hv_values, "hv_visits": visits})  # seed 2: nothing visited
    np.testing.assert_allclose(shares[:2], [[0.0, 1.0], [0.75, 0.25]])
    assert np.all(np.isnan(shares[2]))
    df = pd.DataFrame([{"run": "fence3", "HV values": 3, "seeds": 3, "command": "acslwl-run x"}])
    mean = np.full((5, 2, 2), 1.0 / 3.0)
    mean[1, 1, 1] = 0.9
    text = mod.section(df, {"fence3": (mean, 2)}, 3, ["- `fence3` - `fence2`, bumps, epoch 9: +1.00"])
    assert "acslwl-run x" in text and "over its 2 {D, BT} seeds" in text
    assert "| 2 | 1 | 0.333 | 0.900 | 0.333 | 0.333 | 0.333 |" in text and "bumps, epoch 9: +1.00" in text


def test_testbed_two_names_the_sets_and_their_pairs():
    """scripts/testbed_two.py: each seed's HV1 / HV2 sets, and the (HV1, HV2) pair shares."""
    mod = _load("testbed_two")
    st1 = np.array([[1, 0, 1, 0], [1, 0, 1, 0], [0, 0, 1, 0], [1, 0, 1, 0]], bool)
    st2 = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [1, 0, 1, 0], [0, 0, 0, 0]], bool)
    two = mod.second_hv({"structure": st1, "structure2": st2, "detect2_epoch": np.array([2, 1, 3, -1])})
    np.testing.assert_array_equal(two["added"], [True, True, True, False])
    assert list(two["first"]) == ["D+BT", "D+BT", "BT", "D+BT"] and two["second"][3] == "none"
    text = mod.pair_shares(two)
    assert text.startswith("{D, BT} + {D} 33.3%") and "{BT} + {D, BT} 33.3%" in text and "none" not in text
    assert mod.pair_shares({**two, "added": np.zeros(4, bool)}) == "–"
    assert list(two["holds_d"]) == [True, False, True, False] and list(two["new"]) == [False, False, True, False]
    visits = np.zeros((4, 5, 11, 2, 2))
    visits[:, 1, 0, 1, 0], visits[:, 2, 0, 0, 0] = 3.0, 1.0
    hv, hv2 = np.zeros((4, 5, 11, 2, 2)), np.zeros((4, 5, 11, 2, 2))
    hv[:, 1, :, 1, :], hv2[:, 2] = 0.8, 0.5
    act = mod.second_hv({"structure": st1, "structure2": st2, "detect2_epoch": np.array([2, 1, 3, -1]), "hv": hv,
                         "hv2": hv2, "hv_visits": visits})
    np.testing.assert_allclose(act["active1"], 0.6)  # (3 * 0.8) / 4
    np.testing.assert_allclose(act["active2"], 0.125)  # (1 * 0.5) / 4
