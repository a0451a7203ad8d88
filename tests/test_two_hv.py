"""Two hidden variables (``em.max_hidden = 2``, issue 24): the structure step, the factored M-step
against NumPy counts, the fit's E-step 0, and the engine playing the one-HV bits until HV2 is added."""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax import config as config_lib
from acslwl_jax import params as params_lib
from acslwl_jax.config import ConfigError, load_config
from acslwl_jax.engine import epoch, experiment
from acslwl_jax.model import ddn, detection, em, em_card, em_two
from acslwl_jax.output import stream
from acslwl_jax.vocab import N_SA, N_SF, OBS_CARDS

PRIOR2 = ddn.paper_prior()
PRIOR4 = ddn.with_hv_card(PRIOR2, ddn.TWO_HV_CARD)
D, HA, BT, TVF = range(4)


def _mask(*idx):
    m = np.zeros(4, bool)
    m[list(idx)] = True
    return jnp.asarray(m)


def _epoch_trace(latent_steps, rejected, noise_step=None, t=8):
    """A hand-made epoch of ``t`` steps: latent events at ``latent_steps`` at which the variables
    ``rejected`` reject H0; at ``noise_step`` (not a latent event) every variable rejects."""
    reject = np.zeros((t, 4), bool)
    events = np.zeros(t, bool)
    for i in latent_steps:
        events[i] = True
        reject[i, list(rejected)] = True
    if noise_step is not None:
        reject[noise_step] = True
    return jnp.asarray(reject), jnp.zeros((t, 4)), jnp.asarray(events)


def _structures(epochs, max_hidden=2, rule="differs"):
    """Feed hand-made epochs through detection and the engine's structure step; the HVs' sets after each."""
    static = epoch.Static(t_max=8, max_epochs=len(epochs), test="per_step", min_rejections=1, em_method="hard",
                          em_init="threshold", em_max_iters=5, em_update_hv0=False, em_data="epoch", em_steps=1,
                          em_learning_rate=0.1, max_hidden=max_hidden)
    carry = epoch.init_carry(PRIOR4 if max_hidden == 2 else PRIOR2, static,
                             params_lib.phase2_params(load_config()).rollout)
    out = []
    for e, (reject, s, events) in enumerate(epochs):
        related = detection.related_variables(reject, s, events, 0.05)
        add, hv_on, mask, second, add2 = epoch.structure_step(carry, jnp.array(True), related, jnp.int32(e), rule)
        carry = carry._replace(hv_on=hv_on, related=mask, second=second,
                               detect_epoch=jnp.where(add, e, carry.detect_epoch))
        out.append((np.asarray(mask) & bool(hv_on), None if second is None else np.asarray(second.related)
                    & bool(second.on), None if add2 is None else bool(add2)))
    return carry, out


def test_two_hvs_are_added_with_the_disjoint_sets_their_latent_events_relate():
    epochs = [_epoch_trace([1, 3], (D, BT), noise_step=5),  # HV1: {D, BT} (step 5 is not a latent event)
              _epoch_trace([2, 6], (HA,)),  # a disjoint set: HV2 = {HA}
              _epoch_trace([0], (TVF,))]  # a third set: nothing (at most two HVs)
    carry, out = _structures(epochs)
    np.testing.assert_array_equal(out[0][0], _mask(D, BT))
    assert out[0][1].sum() == 0 and out[0][2] is False  # HV2 never joins in HV1's epoch
    np.testing.assert_array_equal(out[1][0], _mask(D, BT))  # HV1 kept
    np.testing.assert_array_equal(out[1][1], _mask(HA))
    assert out[1][2] is True
    np.testing.assert_array_equal(out[2][0], _mask(D, BT))
    np.testing.assert_array_equal(out[2][1], _mask(HA))
    assert out[2][2] is False
    assert int(carry.detect_epoch) == 0 and int(carry.second.detect_epoch) == 1


def test_a_set_that_coincides_adds_no_second_hv_and_one_hv_never_does():
    same = [_epoch_trace([1], (D, BT)), _epoch_trace([4], (BT, D)), _epoch_trace([], ())]
    _, out = _structures(same)
    assert all(o[1].sum() == 0 for o in out)
    subset = [_epoch_trace([1], (D, BT)), _epoch_trace([4], (D,))]  # "do not completely coincide": {D} != {D, BT}
    _, out = _structures(subset)
    np.testing.assert_array_equal(out[1][1], _mask(D))
    # em.hv2_rule=new_variable: a subset of HV1's set adds nothing; a set with a new variable does.
    _, out = _structures(subset, rule="new_variable")
    assert out[1][1].sum() == 0
    _, out = _structures([_epoch_trace([1], (D, BT)), _epoch_trace([4], (D,)), _epoch_trace([2], (BT, HA))],
                         rule="new_variable")
    assert out[1][1].sum() == 0
    np.testing.assert_array_equal(out[2][1], _mask(HA, BT))
    assert config_lib.HV2_RULES == epoch.HV2_RULES and config_lib.HV2_INITS == em_two.HV2_INITS
    disjoint = [_epoch_trace([1, 3], (D, BT)), _epoch_trace([2, 6], (HA,))]
    carry, out = _structures(disjoint, max_hidden=1)
    assert carry.second is None and all(o[1] is None for o in out)
    np.testing.assert_array_equal(out[1][0], _mask(D, BT))


def _hand_made(n=60, seed=5):
    rng = np.random.default_rng(seed)
    x = np.stack([rng.integers(0, c, n) for c in OBS_CARDS], axis=1)
    xn = np.stack([rng.integers(0, c, n) for c in OBS_CARDS], axis=1)
    a = np.stack([rng.integers(0, N_SF, n), rng.integers(0, N_SA, n)], axis=1)
    valid = np.arange(n) < n - 5
    first = np.zeros(n, bool)
    first[[0, 30]] = True
    return em.Transitions(jnp.asarray(x, jnp.int32), jnp.asarray(xn, jnp.int32), jnp.asarray(a, jnp.int32),
                          jnp.asarray(rng.uniform(0, 1, n), jnp.float32),
                          jnp.asarray(rng.integers(-13, 11, n).astype(float), jnp.float32), jnp.asarray(valid),
                          jnp.asarray(first))


def _np_two_m_step(data, w, z, r1, r2, kappa, update_hv0):
    """The factored M-step of em_two's docstring by explicit loops over transitions (NumPy, float64)."""
    x, xn, a = (np.asarray(v) for v in (data.x, data.x_next, data.action))
    w, z = np.asarray(w, np.float64), np.asarray(z)
    h1, h2 = z % 2, z // 2
    p = []
    for mask, h in ((np.asarray(r1), h1), (np.asarray(r2), h2)):
        pa = np.flatnonzero(mask)
        n = {}
        for i in range(len(w)):
            n.setdefault(tuple(x[i, pa]), np.zeros(2))[h[i]] += w[i]
        table = np.zeros(OBS_CARDS)
        for idx in np.ndindex(*OBS_CARDS):
            c = n.get(tuple(np.asarray(idx)[pa]), np.zeros(2))
            table[idx] = (c[1] + kappa / 2) / (c.sum() + kappa) if c.sum() > 0 else 0.5
        p.append(table if mask.any() else np.zeros(OBS_CARDS))
    cpts = []
    for c, card in enumerate(OBS_CARDS):
        t0 = np.asarray(PRIOR2.cpts[c][..., 0], np.float64)
        child1, child2 = bool(np.asarray(r1)[c]), bool(np.asarray(r2)[c])
        # the slot of row i in the child's own view: joint j, h1, h2, or nothing
        view = z if child1 and child2 else h1 if child1 else h2 if child2 else np.zeros_like(z)
        m = 4 if child1 and child2 else 2
        n = np.zeros((card, card, N_SF, N_SA, m))
        for i in range(len(w)):
            n[xn[i, c], x[i, c], a[i, 0], a[i, 1], view[i]] += w[i]
        col = n.sum(axis=0, keepdims=True)
        learned = np.where(col > 0, (n + kappa * t0[..., None]) / np.where(col > 0, col + kappa, 1), t0[..., None])
        if not update_hv0:
            learned[..., 0] = t0
        if child1 and child2:
            table = learned
        elif child1:
            table = learned[..., [0, 1, 0, 1]]
        elif child2:
            table = learned[..., [0, 0, 1, 1]]
        else:
            table = np.repeat(t0[..., None], 4, axis=-1)
        cpts.append(table)
    return p[0], p[1], cpts


@pytest.mark.parametrize("update_hv0", [False, True])
def test_the_factored_m_step_matches_numpy_counts(update_hv0):
    data = _hand_made()
    w = em.transition_weights(data.utility, data.valid, data.first)
    z = jnp.asarray(np.random.default_rng(1).integers(0, 4, data.valid.shape[0]), jnp.int32)
    r1, r2 = _mask(D, BT), _mask(D, HA)  # D: a child of both; BT: HV1's only; HA: HV2's only; TVF: neither
    got = em_two.m_step(PRIOR4, data, w, z, r1, r2, 1.0, update_hv0)
    p1, p2, cpts = _np_two_m_step(data, w, z, r1, r2, 1.0, update_hv0)
    np.testing.assert_allclose(np.asarray(got.hv), np.stack([p1 * (1 - p2), (1 - p1) * p2, p1 * p2], -1), atol=1e-6)
    g1, g2 = ddn.two_hv_marginals(got.hv)
    np.testing.assert_allclose(np.asarray(g1), p1, atol=1e-6)
    np.testing.assert_allclose(np.asarray(g2), p2, atol=1e-6)
    for c in range(4):
        np.testing.assert_allclose(np.asarray(got.cpts[c]), cpts[c], atol=1e-6, err_msg=str(c))
    np.testing.assert_array_equal(np.asarray(got.children), _mask(D, HA, BT))
    ddn.check_ddn(got)
    # Without HV2 (R2 empty) the M-step is the one-HV M-step in the joint layout, P(HV2 = 1) = 0.
    z1 = z % 2
    alone = em_two.m_step(PRIOR4, data, w, z1, r1, _mask(), 1.0, update_hv0)
    assert float(jnp.max(ddn.two_hv_marginals(alone.hv)[1])) == 0.0
    p1, _, cpts = _np_two_m_step(data, w, z1, r1, _mask(), 1.0, update_hv0)
    np.testing.assert_allclose(np.asarray(ddn.two_hv_marginals(alone.hv)[0]), p1, atol=1e-6)


def test_the_fit_without_hv2_is_the_one_hv_fit_and_hv2_starts_with_what_hv1_leaves():
    # Every row in one (D, BT) cell: HV1's table there is between 0 and 1, so its fit leaves some
    # influenced rows (IP_HV > 0.5) at HV1 = 0, and HV2 starts with them.
    data = _hand_made(seed=3)
    x = np.asarray(data.x).copy()
    x[:, D], x[:, BT] = 2, 0
    data = data._replace(x=jnp.asarray(x))
    r1, r2 = _mask(D, BT), _mask(HA)
    params = em.EMParams(1.0, 1e-6)
    key = jax.random.PRNGKey(4)
    one, res = em.fit(key, PRIOR2, data, r1, r1, params, track_objective=False)
    got, got_res = em_two.fit(key, PRIOR4, data, r1, r2, False, params)
    back = em_two.binary_slots(got)
    for a, b in zip(back.cpts, one.cpts, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(back.hv), np.asarray(one.hv))
    np.testing.assert_array_equal(np.asarray(got.hv[..., 1:]), 0.0)  # P(j = 2) = P(j = 3) = 0
    for t in got.cpts:
        np.testing.assert_array_equal(np.asarray(t[..., 2:]), np.asarray(t[..., :2]))  # slots of h2 = 1 repeat h2 = 0
    np.testing.assert_array_equal(np.asarray(got_res.hv_assign), np.asarray(res.hv_assign))
    # E-step 0 of HV2: z2 = 1[IP_HV > 0.5 and z1 = 0], z1 HV1's final imputation.
    z1 = np.asarray(res.hv_assign)
    z2 = (np.asarray(data.ip_hv) > 0.5) & (z1 == 0) & np.asarray(data.valid)
    np.testing.assert_array_equal(np.asarray(em_two.initial_hv2(key, data, res.hv_assign)), z2)
    influenced = (np.asarray(data.ip_hv) > 0.5) & np.asarray(data.valid)  # em.hv2_init=influenced
    np.testing.assert_array_equal(np.asarray(em_two.initial_hv2(key, data, res.hv_assign, start="influenced")),
                                  influenced)
    assert (influenced & (z1 == 1)).any()  # rows HV1 explains: the variants differ there
    assert z2.any() and (z1 == 1).any()  # the hand-made data exercise both
    full, full_res = em_two.fit(key, PRIOR4, data, r1, r2, True, params)
    ddn.check_ddn(full)
    assert set(np.unique(np.asarray(full_res.hv_assign))) <= {0, 1, 2, 3}
    assert bool(full_res.converged)
    # converged hard EM: the final imputation is the E-step of the final model (a fixed point)
    np.testing.assert_array_equal(np.asarray(em_card.e_step(full, data)), np.asarray(full_res.hv_assign))


@pytest.mark.parametrize(("overrides", "match"), [
    ({"em.max_hidden": 3}, "em.max_hidden"),
    ({"em.max_hidden": 2, "em.hv_card": 3}, "em.max_hidden"),
    ({"em.max_hidden": 2, "em.tying": "shared"}, "em.max_hidden"),
    ({"em.max_hidden": 2, "em.data": "posterior"}, "em.max_hidden"),
    ({"em.max_hidden": 2, "em.method": "gradient"}, "em.max_hidden"),
    ({"em.max_hidden": 2, "em.hv2_rule": "subset"}, "em.hv2_rule"),
    ({"em.max_hidden": 2, "em.hv2_init": "all"}, "em.hv2_init"),
])
def test_the_config_refuses_what_two_hvs_do_not_build(overrides, match):
    with pytest.raises(ConfigError, match=match):
        load_config(overrides=overrides)


def _run(max_hidden):
    cfg = config_lib.load_config(overrides={"experiment.n_seeds": 32, "experiment.t_max": 40,
                                            "experiment.max_epochs": 4, "em.max_iters": 10, "output.trace_seeds": 0,
                                            "env.patch": True, "em.max_hidden": max_hidden})
    static, phase_params, spec = params_lib.phase2_inputs(cfg)
    prior = params_lib.paper_prior(cfg)
    if max_hidden == 2:
        prior = ddn.with_hv_card(prior, ddn.TWO_HV_CARD)
    return experiment.run_phase2(static, phase_params, spec, prior=prior)


def test_the_engine_plays_the_one_hv_bits_until_hv2_is_added():
    one, two = _run(1), _run(2)
    cpts = stream.cpt_arrays(two)
    d2 = cpts["detect2_epoch"]
    assert (d2 >= 0).any(), "no seed added a second HV: the comparison below would test nothing"
    epochs = np.arange(one.summary.bumps.shape[1])[None, :]
    before = epochs < np.where(d2 >= 0, d2, 99)[:, None]  # [seed, epoch]: played and fitted with HV1 alone
    for name in one.summary._fields:
        a, b = np.asarray(getattr(one.summary, name)), np.asarray(getattr(two.summary, name))
        np.testing.assert_array_equal(a[before], b[before], err_msg=name)
    # The second HV: a set that does not coincide with HV1's, added after HV1, its table 0 without it.
    with_two = d2 >= 0
    assert np.all(cpts["detect_epoch"][with_two] < d2[with_two])
    assert np.all(np.any(cpts["structure2"][with_two] != cpts["structure"][with_two], axis=1))
    assert np.all(cpts["structure2"][with_two].any(axis=1)) and not cpts["structure2"][~with_two].any()
    np.testing.assert_array_equal(cpts["hv2"][~with_two], 0.0)
    assert cpts["cpt_BT"].shape[-1] == 4 and cpts["cpt_BT_binary"].shape[-1] == 2
    assert stream.claims_hv_card(cpts) == 2
    for v in cpts.values():
        if np.asarray(v).dtype.kind == "f":
            assert np.all(np.isfinite(v))
    ddn.check_ddn(jax.tree.map(np.asarray, two.final.model))


def test_the_summary_reports_the_second_hv_and_shards_merge_to_the_single_run(tmp_path):
    """``summary.json["second_hv"]`` from the CPTs, printed by the CLI; shards of a two-HV run merge to the
    single run's summary (the claims read HV1 there too)."""
    import json
    import os
    import subprocess
    import sys

    from acslwl_jax.output import aggregate

    def cli(*args):
        env = dict(os.environ)
        env["PYTHONPATH"] = str(pathlib.Path(__file__).resolve().parents[1])
        env.setdefault("JAX_COMPILATION_CACHE_DIR",
                       env.get("ACSLWL_TEST_CACHE", str(pathlib.Path.home() / ".cache" / "acslwl-jax-tests")))
        proc = subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *args], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
        return proc.stdout

    tiny = ["experiment.t_max=30", "experiment.max_epochs=3", "em.max_iters=5", "output.progress=false",
            "em.max_hidden=2", "env.patch=true"]
    out = cli("experiment.n_seeds=64", f"output.dir={tmp_path / 'one'}", *tiny)
    summary = json.loads((tmp_path / "one" / "summary.json").read_text())
    structure2 = stream.read_cpts(tmp_path / "one", keys=("structure2",))["structure2"]
    two = summary["second_hv"]
    assert two["added_rate"]["k"] == int(structure2.any(axis=1).sum()) and two["added_rate"]["n"] == 64
    assert sum(v["k"] for v in two["structure_sets"].values()) == 64
    assert "second hidden variable added:" in out
    for start in (0, 32):
        cli("experiment.n_seeds=32", f"experiment.seed_start={start}", f"output.dir={tmp_path / f's{start}'}", *tiny)
    _, merged = aggregate.merge_shards([tmp_path / "s32", tmp_path / "s0"])
    assert json.loads(json.dumps(merged)) == summary


def test_the_joint_layout_is_the_mixture_over_both_hvs():
    """The predictive and the MEU tables of a two-HV model read the 4 slots as the mixture
    ``sum_{h1, h2} P(h1 | x) P(h2 | x) prod_c T_c[x'_c | x_c, a, (h1, h2)]`` (NumPy, by the HVs' own tables)."""
    data = _hand_made()
    w = em.transition_weights(data.utility, data.valid, data.first)
    z = jnp.asarray(np.random.default_rng(2).integers(0, 4, data.valid.shape[0]), jnp.int32)
    model = em_two.m_step(PRIOR4, data, w, z, _mask(D, BT), _mask(D, HA), 1.0)
    p1, p2 = (np.asarray(p, np.float64) for p in ddn.two_hv_marginals(model.hv))
    cpts = [np.asarray(t, np.float64) for t in model.cpts]
    for x, a in (((2, 4, 0, 1), (3, 5)), ((1, 7, 1, 0), (0, 9)), ((4, 0, 0, 0), (4, 2))):
        got = np.asarray(ddn.predictive_joint(model, jnp.asarray(x), jnp.asarray(a)), np.float64)
        want = np.zeros(OBS_CARDS)
        for h1 in (0, 1):
            for h2 in (0, 1):
                j = h1 + 2 * h2
                weight = (p1[x] if h1 else 1 - p1[x]) * (p2[x] if h2 else 1 - p2[x])
                cols = [cpts[c][:, x[c], a[0], a[1], j] for c in range(4)]
                want += weight * np.einsum("a,b,c,d->abcd", *cols)
        np.testing.assert_allclose(got, want, atol=1e-6)
        assert abs(got.sum() - 1.0) < 1e-5
    # The one-HV model in the joint layout (HV2 absent) decides and predicts as the binary model.
    one = em_two.binary_slots(em_two.embed(em_two.binary_slots(model)))
    two = em_two.embed(one)
    for a, b in zip(jax.tree.leaves(ddn.policy_of(one)), jax.tree.leaves(ddn.policy_of(two)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_run_phase2_refuses_a_prior_without_the_slots_of_two_hvs():
    cfg = config_lib.load_config(overrides={"experiment.n_seeds": 32, "em.max_hidden": 2})
    static, phase_params, spec = params_lib.phase2_inputs(cfg)
    with pytest.raises(ValueError, match="em.max_hidden=2 needs a prior"):
        experiment.run_phase2(static, phase_params, spec, prior=PRIOR2)
    one = params_lib.phase2_static(config_lib.load_config(overrides={"experiment.n_seeds": 32}))
    with pytest.raises(ValueError, match="needs em.max_hidden=2"):
        experiment.run_phase2(one, phase_params, spec, prior=PRIOR4)


def test_where_any_tree_is_the_plain_where_under_vmap():
    calls = []

    def fn(inputs):
        calls.append(1)  # traced once per trace of the branch that computes it
        a, b = inputs
        return {"s": a * 2.0 + b, "t": (a - b, jnp.sin(a))}

    def plain(p, a, b):
        new = fn((a, b))
        return jax.tree.map(lambda x, y: jnp.where(p, x, y), new, {"s": a, "t": (b, a)})

    def tree(p, a, b):
        return em.where_any_tree(p, fn, {"s": a, "t": (b, a)}, (a, b))

    a, b = jnp.linspace(0.0, 1.0, 6), jnp.linspace(2.0, 3.0, 6)
    for p in (jnp.array([True, False, True, False, False, True]), jnp.zeros(6, bool), jnp.ones(6, bool)):
        got, want = jax.jit(jax.vmap(tree))(p, a, b), jax.jit(jax.vmap(plain))(p, a, b)
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    one = em.where_any_tree(jnp.array(False), fn, {"s": a[0], "t": (b[0], a[0])}, (a[0], b[0]))
    assert float(one["s"]) == float(a[0])  # unbatched: the plain where
