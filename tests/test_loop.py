"""The learning loop across epochs (SPEC §5-§7): em.data=posterior, em.hv_estimator, the stopping
metrics of experiment.stop and the floor-invariant surprise statistics."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats as st
from test_em import BT_D, BT_ONLY, make_scripted, params, to_transitions

from acslwl_jax import params as params_lib
from acslwl_jax.config import ConfigError, load_config
from acslwl_jax.engine import epoch, experiment, summary
from acslwl_jax.model import ddn, em


def _concat(a: em.Transitions, b: em.Transitions) -> em.Transitions:
    return jax.tree.map(lambda u, v: jnp.concatenate([u, v]), a, b)


def _split(d, n):
    a = {k: v[:n] for k, v in d.items()}
    b = {k: v[n:] for k, v in d.items()}
    b["first"] = b["first"].copy()
    b["first"][0] = True
    return to_transitions(a), to_transitions(b)


def _fence_data(n_up, n_down, seed):
    """Hand-made epoch at the fence: BT_t = 1, one action; BT' = 1 (IP_HV 0.9) or 0 (IP_HV 0.1).

    With the HV's parent and child {BT} the imputation HV_i = BT'_i is a fixed point of every
    E-step (BT' = 1 is likelier under the learned h = 1 column, BT' = 0 under the prior's h = 0).
    """
    r = np.random.default_rng(seed)
    n = n_up + n_down
    bt_next = np.r_[np.ones(n_up), np.zeros(n_down)].astype(np.int32)
    r.shuffle(bt_next)
    x = np.tile(np.array([[2, 5, 1, 0]], np.int32), (n, 1))
    xn = x.copy()
    xn[:, 2] = bt_next
    return dict(x=x, x_next=xn, action=np.tile(np.array([[1, 5]], np.int32), (n, 1)),
                ip_hv=np.where(bt_next == 1, 0.9, 0.1), utility=np.round(r.uniform(-5, 5, n), 2),
                valid=np.ones(n, bool), first=np.arange(n) == 0)


@pytest.mark.parametrize("case", ["scripted_max_iters_0", "fence_max_iters_50"])
def test_posterior_equals_cumulative_when_imputations_are_fixed(case):
    """posterior = cumulative when the old transitions keep the imputation of the fit they entered.

    ``scripted_max_iters_0``: the imputation is E-step 0 (IP_HV > 0.5) in both by construction;
    ``fence_max_iters_50``: iterated EM on hand-made data whose imputation is a fixed point. The
    precondition (the cumulative fit's final imputation of epoch A equals the epoch-A fit's) is
    asserted, then the parameters must agree.
    """
    if case == "scripted_max_iters_0":
        d, _ = make_scripted(3, n=600, noise=0.0)
        a, b = _split(d, 300)
        mask, max_iters = BT_D, 0
    else:
        a, b = to_transitions(_fence_data(12, 18, 0)), to_transitions(_fence_data(10, 20, 1))
        mask, max_iters = BT_ONLY, 50
    n_a = a.x.shape[0]
    prior = ddn.paper_prior()
    p = params(1.0)
    key = jax.random.key(0)
    fit = lambda data, extra=None: em.fit_hard(key, prior, data, mask, mask, p, max_iters=max_iters,  # noqa: E731
                                               extra=extra, track_objective=False)
    m_a, r_a = fit(a)
    w_a = em.transition_weights(a.utility, a.valid, a.first)
    counts = em.sufficient_counts(a, w_a, r_a.hv_assign)
    m_post, _ = fit(b, counts)
    m_cum, r_cum = fit(_concat(a, b))
    np.testing.assert_array_equal(np.asarray(r_cum.hv_assign[:n_a]), np.asarray(r_a.hv_assign))
    np.testing.assert_allclose(np.asarray(m_post.hv), np.asarray(m_cum.hv), atol=1e-6)
    for tp, tc in zip(m_post.cpts, m_cum.cpts, strict=True):
        np.testing.assert_allclose(np.asarray(tp), np.asarray(tc), atol=1e-6)
    # and posterior differs from fitting epoch B alone (the counts matter)
    m_b, _ = fit(b)
    diffs = [np.max(np.abs(np.asarray(u) - np.asarray(v))) for u, v in zip(m_b.cpts, m_post.cpts, strict=True)]
    assert max(diffs + [np.max(np.abs(np.asarray(m_b.hv) - np.asarray(m_post.hv)))]) > 1e-3


def test_hv_estimator_mle_matches_numpy_count():
    """em.hv_estimator=mle: P(HV=1 | BT, D) = n_1 / n over the hand-made data (0.5 where n = 0)."""
    x = np.array([[1, 5, 1, 0], [1, 3, 1, 1], [1, 5, 1, 0], [2, 5, 1, 0], [2, 0, 0, 0], [0, 5, 0, 1]], np.int32)
    z = np.array([1, 1, 0, 1, 0, 0], np.int32)
    n = len(x)
    data = em.Transitions(x=jnp.asarray(x), x_next=jnp.asarray(x), action=jnp.zeros((n, 2), jnp.int32),
                          ip_hv=jnp.asarray(z, float), utility=jnp.zeros(n), valid=jnp.ones(n, bool),
                          first=jnp.zeros(n, bool).at[0].set(True))
    w = np.ones(n)
    model = em.m_step(ddn.paper_prior(), data, jnp.asarray(w), jnp.asarray(z), BT_D, BT_D, 1.0,
                      hv_estimator="mle")
    expect = np.full((5, 2), 0.5)
    for d in range(5):
        for bt in range(2):
            sel = (x[:, 0] == d) & (x[:, 2] == bt)
            if sel.any():
                expect[d, bt] = (w[sel] * z[sel]).sum() / w[sel].sum()
    got = np.asarray(model.hv)  # [d, ha, bt, tvf], constant along HA and TVF
    for ha in (0, 7):
        for tvf in (0, 1):
            np.testing.assert_allclose(got[:, ha, :, tvf], expect, atol=1e-7)
    # map keeps the kappa/2 pseudo-count: the (D=1, BT=1) cell is (2 + 0.5) / (3 + 1)
    m_map = em.m_step(ddn.paper_prior(), data, jnp.asarray(w), jnp.asarray(z), BT_D, BT_D, 1.0)
    np.testing.assert_allclose(float(m_map.hv[1, 0, 1, 0]), 2.5 / 4.0, atol=1e-7)
    np.testing.assert_allclose(float(model.hv[1, 0, 1, 0]), 2.0 / 3.0, atol=1e-7)
def _visits(hv_cells=(), child_cols=()):
    """Visits with 1 at the given HV states and (child, x_c, sf, sa) columns."""
    hv = np.zeros((5, 11, 2, 2))
    for cell in hv_cells:
        hv[cell] = 1.0
    child = [np.zeros((k, 5, 11)) for k in (5, 11, 2, 2)]
    for c, xc, sf, sa in child_cols:
        child[c][xc, sf, sa] = 1.0
    return em.Visits(jnp.asarray(hv, jnp.float32), tuple(jnp.asarray(t, jnp.float32) for t in child))


def test_visited_tv_on_hand_made_cpt_pairs():
    """TV over the HV table and child columns visited in both epochs, weighted by this epoch's visits."""
    old = ddn.with_hidden_variable(ddn.paper_prior(), BT_ONLY, BT_ONLY)
    hv = np.asarray(old.hv).copy()
    assert hv[2, 5, 1, 0] == 0.0  # no HV yet: P(HV=1 | .) = 0
    hv[2, 5, 1, 0] = 0.75  # visited state: |0.75 - 0| = 0.75
    hv[0, 0, 0, 0] = 0.9  # unvisited in the previous epoch: left out
    bt = np.asarray(old.cpts[2]).copy()
    bt[:, 1, 1, 5, 1] = [0.1, 0.9]  # visited column (BT=1, sf=1, sa=5), h=1
    old_bt = np.asarray(old.cpts[2]).copy()
    tv_col = 0.5 * np.abs(bt[:, 1, 1, 5, 1] - old_bt[:, 1, 1, 5, 1]).sum()
    bt[:, 0, 3, 3, 1] = [0.0, 1.0]  # a column first visited now: left out
    new = old._replace(hv=jnp.asarray(hv), cpts=(old.cpts[0], old.cpts[1], jnp.asarray(bt), old.cpts[3]))
    prev = _visits([(2, 5, 1, 0)], [(2, 1, 1, 5)])
    now_hv = np.zeros((5, 11, 2, 2))
    now_hv[2, 5, 1, 0] = 3.0
    now_hv[0, 0, 0, 0] = 2.0
    now_child = [np.zeros((k, 5, 11)) for k in (5, 11, 2, 2)]
    now_child[2][1, 1, 5] = 1.0
    now_child[2][0, 3, 3] = 4.0
    now = em.Visits(jnp.asarray(now_hv, jnp.float32), tuple(jnp.asarray(t, jnp.float32) for t in now_child))
    got = float(em.visited_tv(new, old, prev, now))
    assert tv_col == pytest.approx(0.5)  # prior column (0.6, 0.4) -> (0.1, 0.9)
    expect = (3.0 * 0.75 + 1.0 * tv_col) / (3.0 + 1.0)
    np.testing.assert_allclose(got, expect, rtol=1e-5)
    # identical fits: 0; no column visited in both epochs: 1 (no evidence of convergence)
    assert float(em.visited_tv(old, old, prev, now)) == 0.0
    assert float(em.visited_tv(new, old, _visits(), now)) == 1.0
    # a child column of a variable that is not a child of the HV does not count
    d_only = new._replace(children=jnp.asarray([True, False, False, False]))
    np.testing.assert_allclose(float(em.visited_tv(d_only, old, prev, now)), 0.75, rtol=1e-5)


STATE = (2, 5, 1, 0)  # D = 2, HA = 5, touching the fence, target not in view


def _bt_column(model, sf, sa, p_bump):
    """``model`` with its BT child's h = 1 column (BT_t = 1, sf, sa) set to P(BT' = 1) = p_bump."""
    bt = np.asarray(model.cpts[2]).copy()
    bt[:, 1, sf, sa, 1] = [1.0 - p_bump, p_bump]
    return model._replace(cpts=(model.cpts[0], model.cpts[1], jnp.asarray(bt, model.cpts[2].dtype), model.cpts[3]))


def _fence_pair():
    """Hand-made fits of two epochs at the fence (HV on, structure {BT}).

    ``old`` (the fit after the previous epoch) learned that the action it used at BT = 1, ``a_old``,
    bumps (P(BT'=1 | h=1) = 0.9); its MEU action at :data:`STATE` is then another one, ``a_star``.
    This epoch the agent tries ``a_star`` for the first time at the fence and bumps, so ``new`` learns
    that column too, and the MEU action at the state changes: what the agent does is not settled.
    Every other column and the HV table are the same in both fits.
    """
    base = ddn.with_hidden_variable(ddn.paper_prior(), BT_ONLY, BT_ONLY)
    hv = np.zeros((5, 11, 2, 2), np.float32)
    hv[:, :, 1, :] = 0.75  # P(HV=1 | BT=1), as after a fit at the fence
    a_old = (1, 5)
    old = _bt_column(base._replace(hv=jnp.asarray(hv)), *a_old, 0.9)
    p_old = ddn.policy_of(old)
    a_star = tuple(int(v) for v in np.asarray(p_old.action[STATE]))
    assert a_star != a_old  # the old fit already avoids the action it learned from
    new = _bt_column(old, *a_star, 0.9)
    p_new = ddn.policy_of(new)
    assert tuple(int(v) for v in np.asarray(p_new.action[STATE])) != a_star  # precondition: the policy moves
    prev = _visits([STATE], [(2, 1, *a_old)])
    now = _visits([STATE], [(2, 1, *a_star)])
    return old, p_old, new, p_new, prev, now


def test_stop_rule_a_newly_tried_action_that_changes_the_policy_is_not_converged():
    """SPEC §6: between two fits where the action tried for the first time moves its column and the
    policy, ``stable`` (and ``policy``) say not converged; ``visited_tv`` alone compares only the
    columns visited in both epochs (none moved) and calls it converged, which is the defect."""
    old, p_old, new, p_new, prev, now = _fence_pair()
    m = epoch.convergence_metrics(new, p_new, old, p_old, prev, now)
    assert float(m["visited_tv"]) == 0.0  # the only column visited in both epochs did not move ...
    assert float(m["policy_change"]) == 1.0  # ... yet the MEU action of the one visited state changed
    # either-epoch TV: the newly tried column moved from the prior (L, 1 - L) to (0.1, 0.9), weight 1; the
    # state (1 + 1 visits) and the old column (1 visit) did not move
    a_star = tuple(int(v) for v in np.asarray(p_old.action[STATE]))
    prior_stay = float(np.asarray(old.cpts[2])[0, 1, a_star[0], a_star[1], 1])
    np.testing.assert_allclose(float(m["visited_tv_either"]), abs(prior_stay - 0.1) / 4.0, rtol=1e-5)
    tol = 0.05
    conv = {rule: bool(epoch.stop_rule(rule, m, tol)[1]) for rule in ("stable", "policy", "visited_tv")}
    assert conv == {"stable": False, "policy": False, "visited_tv": True}
    # the same fits compared with themselves: converged under every rule
    same = epoch.convergence_metrics(new, p_new, new, p_new, prev, now)
    assert all(bool(epoch.stop_rule(rule, same, tol)[1]) for rule in ("stable", "policy", "visited_tv",
                                                                          "max_change"))


def test_stop_rule_stable_needs_both_the_policy_and_the_tv():
    """``stable`` = unchanged policy AND the either-epoch TV below epoch_tol: a TV move that leaves the
    policy alone converges under ``policy`` but not under ``stable``; the reported metric is the TV."""
    old, p_old, _, _, prev, now = _fence_pair()
    a_star = tuple(int(v) for v in np.asarray(p_old.action[STATE]))
    # the newly tried column moves toward *less* bumping: the MEU action stays a_star
    calmer = _bt_column(old, *a_star, 0.05)
    p_calmer = ddn.policy_of(calmer)
    assert tuple(int(v) for v in np.asarray(p_calmer.action[STATE])) == a_star
    m = epoch.convergence_metrics(calmer, p_calmer, old, p_old, prev, now)
    assert float(m["policy_change"]) == 0.0 and float(m["visited_tv"]) == 0.0
    metric, stable = epoch.stop_rule("stable", m, 0.05)
    assert float(metric) == pytest.approx(float(m["visited_tv_either"])) and float(metric) > 0.05
    assert not bool(stable) and bool(epoch.stop_rule("policy", m, 0.05)[1])
    assert bool(epoch.stop_rule("stable", m, 0.5)[1])  # below a looser tolerance it converges
    with pytest.raises(ValueError, match="experiment.stop"):
        epoch.stop_rule("never", m, 0.05)


def test_visited_tv_either_weights_the_columns_of_both_epochs():
    """em.visited_tv(either=True): every column visited in either epoch, weighted by its visits in both."""
    old = ddn.with_hidden_variable(ddn.paper_prior(), BT_ONLY, BT_ONLY)
    hv = np.asarray(old.hv).copy()
    hv[2, 5, 1, 0] = 0.75  # visited in both epochs (1 + 3 visits): |0.75 - 0|
    hv[0, 0, 0, 0] = 0.9  # visited now only (2 visits)
    hv[4, 0, 0, 0] = 0.3  # visited in neither: left out
    new = old._replace(hv=jnp.asarray(hv))
    prev = _visits([(2, 5, 1, 0)])
    now_hv = np.zeros((5, 11, 2, 2))
    now_hv[2, 5, 1, 0], now_hv[0, 0, 0, 0] = 3.0, 2.0
    now = em.Visits(jnp.asarray(now_hv, jnp.float32), _visits().child)
    expect = (4.0 * 0.75 + 2.0 * 0.9) / (4.0 + 2.0)
    np.testing.assert_allclose(float(em.visited_tv(new, old, prev, now, either=True)), expect, rtol=1e-5)
    np.testing.assert_allclose(float(em.visited_tv(new, old, prev, now)), 0.75, rtol=1e-5)  # both: one state
    assert float(em.visited_tv(new, old, _visits(), _visits(), either=True)) == 1.0  # nothing visited


def test_policy_change_counts_visited_states_only():
    prior = ddn.paper_prior()
    visited = np.zeros((5, 11, 2, 2), bool)
    visited[2, 5, 1, 0] = visited[3, 5, 0, 0] = True
    p_prior = ddn.policy_of(prior)
    assert float(epoch.policy_change(p_prior, p_prior, jnp.asarray(visited))) == 0.0
    # make bumping certain for every action at BT=1 except (sf=0, sa=10): the MEU action there changes
    bt = np.asarray(prior.cpts[2]).copy()
    bt[:, 1] = np.array([0.0, 1.0])[:, None, None, None]
    bt[:, 1, 0, 10] = np.array([1.0, 0.0])[:, None]
    other = prior._replace(cpts=(prior.cpts[0], prior.cpts[1], jnp.asarray(bt), prior.cpts[3]))
    p_other = ddn.policy_of(other)
    a_old = epoch.policy_actions(p_prior)
    a_new = epoch.policy_actions(p_other)
    assert int(a_new[2, 5, 1, 0]) == 10 and int(a_old[2, 5, 1, 0]) != 10
    np.testing.assert_allclose(float(epoch.policy_change(p_other, p_prior, jnp.asarray(visited))), 0.5)


@pytest.mark.parametrize("k", [0, 1, 2, 7, 10, 23, 40])
def test_masked_median_and_trimmed_mean_match_numpy_scipy(k):
    r = np.random.default_rng(k)
    values = r.normal(size=40).astype(np.float32)
    mask = np.zeros(40, bool)
    mask[r.choice(40, k, replace=False)] = True
    med, trim = summary.masked_median_trimmed(jnp.asarray(values), jnp.asarray(mask))
    if k == 0:
        assert float(med) == 0.0 and float(trim) == 0.0
        return
    np.testing.assert_allclose(float(med), np.median(values[mask]), rtol=1e-6)
    np.testing.assert_allclose(float(trim), st.trim_mean(values[mask], 0.1), rtol=1e-5)


SMALL = {"experiment.n_seeds": 32, "experiment.t_max": 30, "experiment.max_epochs": 3, "em.max_iters": 10,
         "output.trace_seeds": 0}


@pytest.fixture(scope="module")
def small_runs():
    """A small run with the default floors (1e-12) and with both floors at 1e-6."""
    out = {}
    for floor in (1e-12, 1e-6):
        cfg = load_config(overrides={**SMALL, "surprise.p_floor": floor, "surprise.v_floor": floor})
        static, phase_params, spec = params_lib.phase2_inputs(cfg)
        out[floor] = experiment.run_phase2(static, phase_params, spec, prior=params_lib.paper_prior(cfg),
                                           control_params=params_lib.control_params(cfg, phase_params))
    return out


def test_floor_invariant_statistics_do_not_depend_on_the_floors(small_runs):
    a, b = small_runs[1e-12].summary, small_runs[1e-6].summary
    # the trajectories are the same ...
    np.testing.assert_array_equal(a.bumps, b.bumps)
    np.testing.assert_array_equal(a.steps, b.steps)
    # ... every floor-invariant column is unchanged ...
    for name in ("reject_share", "n_impossible", "cs_median", "cs_trimmed"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-5, atol=1e-6, err_msg=name)
    # ... while the floor-dependent epoch means move where an impossible outcome occurred
    impossible = np.asarray(a.n_impossible)[..., 0] > 0
    assert impossible.any()
    assert np.all(np.asarray(a.mean_cs)[..., 0][impossible] > np.asarray(b.mean_cs)[..., 0][impossible])


def test_run_reports_stop_epoch_metric_and_control(small_runs):
    res = small_runs[1e-12]
    s = res.summary
    stop = np.asarray(res.final.stop_epoch)
    stopped = np.asarray(s.stopped)
    for i in range(stop.size):
        if stop[i] >= 0:
            assert not stopped[i, stop[i] - 1] and stopped[i, stop[i]]
            # stable is the default rule: at the converging fit the policy on the states visited in
            # either epoch is unchanged and the either-epoch TV (the metric) is below the tolerance
            assert 0.0 <= s.stop_metric[i, stop[i]] < 0.05
            assert s.stop_metric[i, stop[i]] == s.visited_tv_either[i, stop[i]]
            assert s.policy_change[i, stop[i]] == 0.0
            assert np.all(s.stop_metric[i, stop[i] + 1:] == -1.0)  # no fit after stopping
        else:
            assert not stopped[i].any()
    assert res.control is not None and np.asarray(res.control.steps).shape == (32, 1)
    # the control plays epoch 0 of the same seeds without the fence: no bump at all
    assert int(np.asarray(res.control.bumps).sum()) == 0 and int(np.asarray(s.bumps)[:, 0].sum()) > 0


def test_new_config_keys_are_validated():
    for key, value in (("em.data", "all"), ("em.hv_estimator", "mode"), ("experiment.stop", "never"),
                       ("experiment.control", "barrier")):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            load_config(overrides={key: value})
    with pytest.raises(ConfigError, match="experiment.max_epochs"):
        load_config(overrides={"experiment.t_max": 100_000, "experiment.max_epochs": 11})
    cfg = load_config()
    assert (cfg.em.data, cfg.experiment.stop, cfg.experiment.max_epochs, cfg.experiment.epoch_tol) == (
        "cumulative", "stable", 10, 0.05)


def test_phase1_parents_union_gives_bt_the_action_parents():
    """phase1.parents=union: BT' has at least {SF, SA, BT} (discovery alone finds only BT without the
    fence), its learned CPT depends on the action where data exist; paper: exactly SF, SA, own."""
    from acslwl_jax import api
    from acslwl_jax.model import discovery as disc

    base = ["experiment.n_seeds=4", "phase1.steps=2000", "experiment.seed=3"]
    found = {}
    for mode in ("discovered", "union", "paper"):
        found[mode] = api.run_phase1(overrides=[*base, f"phase1.parents={mode}"])
    assert found["union"].report["parents"] == "union"
    names = disc.CANDIDATE_NAMES
    bt = disc.OBS_NAMES.index("BT")
    want = [names.index(c) for c in ("SF", "SA", "BT")]
    union, discovered, paper = (found[m].raw.parents for m in ("union", "discovered", "paper"))
    assert np.all(union[:, bt][:, want])
    assert not np.any(discovered[:, bt, :2])  # no action parent of BT' without the fence
    assert np.all(union >= discovered)  # union only adds
    assert np.all(paper[:, :, :2]) and np.all(paper.sum(axis=-1) == 3)  # SF, SA and the own value only
    # the BT' CPT at BT = 0 depends on the action with union (per-action counts), not without
    cpt_u = np.asarray(found["union"].priors.cpts[2])[:, 1, 0, :, :, 0]  # P(BT'=1 | BT=0, sf, sa)
    cpt_d = np.asarray(found["discovered"].priors.cpts[2])[:, 1, 0, :, :, 0]
    assert np.all(np.ptp(cpt_u.reshape(4, -1), axis=1) > 0)
    assert np.all(np.ptp(cpt_d.reshape(4, -1), axis=1) == 0)
    np.testing.assert_allclose(np.asarray(found["union"].priors.cpts[2])[:, :, 1], 0.5, atol=1e-6)
    with pytest.raises(ConfigError, match=r"phase1\.parents"):
        load_config(overrides={"phase1.parents": "all"})
