"""The model world (acslwl_jax.engine.worlds.model_world): a ground truth for the surprise tests and EM.

Statistical checks use fixed keys and state their tolerances: binomial counts within 4 standard
deviations of their exact expectation; sample means within 4 standard errors.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax import config, params
from acslwl_jax.engine import epoch, rollout
from acslwl_jax.engine.worlds import model_world as W
from acslwl_jax.model import ddn, detection, em, env, surprise

PRIOR = ddn.paper_prior(0.2)
RP = rollout.make_rollout_params(env.EnvParams(), alpha=0.05)
ALPHAS = (0.01, 0.05, 0.1, 0.2)
H0 = W.world_from_settings(0.0)


@functools.cache
def batched_rollout(t_max: int, episodic: bool = True):
    """jit(vmap over seeds) of the rollout in the model world: (keys, model, world) -> (trace, L)."""
    world = W.ModelWorld(episodic=episodic)

    def fn(k, m, w):
        trace = rollout.rollout(k, world, w, m, RP, t_max)
        return trace, trace.world_latent

    return jax.jit(jax.vmap(fn, in_axes=(0, None, None)))


def keys(seed: int, n: int):
    return jax.random.split(jax.random.PRNGKey(seed), n)


# ---------------------------------------------------------------------------------- the world


def test_effect_zero_world_is_the_prior_and_starts_at_the_detour_start():
    cfg = config.load_config()  # world.effect = 0 by default
    w = params.world_params(cfg)
    for t, t0 in zip(w.truth.cpts, PRIOR.cpts, strict=True):
        np.testing.assert_array_equal(np.asarray(t), np.asarray(t0))
    assert float(jnp.max(w.truth.hv)) == 0.0
    assert not bool(jnp.any(w.truth.parents)) and not bool(jnp.any(w.truth.children))
    # D bin of |(10, 7.5) - (1, 7.5)| = 9 with d_max = sqrt(325): bin 2; HA = 0: bin 5.
    np.testing.assert_array_equal(np.asarray(w.start_x), [2, 5, 0, 0])
    assert w.start_x.dtype == jnp.int32


def test_latent_cpt_and_switched_columns():
    cfg = config.load_config(overrides={"world.effect": 0.5, "world.latent_rate": 0.3,
                                        "world.parents": ["BT", "D"],
                                        "world.children": ["BT", "D"]})
    truth = params.world_params(cfg).truth
    ddn.check_ddn(truth)
    hv = np.asarray(truth.hv)
    # Active cells: D in {1, 2} and BT = 0 (any HA, TVF).
    np.testing.assert_allclose(hv[[1, 2]][:, :, 0, :], 0.3, rtol=1e-6)
    assert hv[[0, 3, 4]].max() == 0.0 and hv[:, :, 1, :].max() == 0.0
    np.testing.assert_array_equal(np.asarray(truth.children), [True, False, True, False])
    bt = np.asarray(truth.cpts[2], np.float64)
    t0 = np.asarray(PRIOR.cpts[2], np.float64)[..., 0]
    # least likely BT' from BT = 0 is 1 (prob 0.01 or 0.05): half of the mass moves there.
    one_hot = np.array([0.0, 1.0])[:, None, None]
    np.testing.assert_allclose(bt[:, 0, :, :, 1], 0.5 * t0[:, 0] + 0.5 * one_hot, atol=1e-6)
    d = np.asarray(truth.cpts[0], np.float64)
    # From D = 2 with SF = 4 the least likely D' are 0, 3, 4 (prob 0): ties go to the worst, 4.
    assert d[4, 2, 4, 5, 1] == pytest.approx(0.5) and d[1, 2, 4, 5, 1] == pytest.approx(1 / 3)
    for k in (1, 3):  # non-children are untouched
        np.testing.assert_array_equal(np.asarray(truth.cpts[k][..., 1]),
                                      np.asarray(truth.cpts[k][..., 0]))
    blocked = W.world_from_settings(1.0, ("D", "HA"), ("D", "HA"), switch="blocked").truth
    np.testing.assert_allclose(np.asarray(blocked.cpts[0])[:, 3, 4, 5, 1], np.eye(5)[3])
    np.testing.assert_allclose(np.asarray(blocked.cpts[1])[:, 7, 4, 5, 1], np.eye(11)[7])
    hv = np.asarray(blocked.hv)  # D in {1, 2} and HA in {4, 5, 6}
    assert hv[1, 5, 1, 1] == pytest.approx(0.5) and hv[1, 3].max() == 0.0 and hv[0].max() == 0.0


# ---------------------------------------------------------------------------------- H0: sizes


def test_first_step_rejection_rates_match_the_exact_levels():
    """World = model: at step 0 (fixed x, MEU action) each variable's per-step test rejects with
    the exact probability ``sum_j P(x'=j) 1[C_S(j) >= z]`` (binomial, 4 sigma)."""
    n = 20000
    trace, latent_l = batched_rollout(1)(keys(0, n), PRIOR, H0)
    assert not bool(jnp.any(latent_l))
    x0, a0 = H0.start_x, trace.action[0, 0]
    np.testing.assert_array_equal(np.asarray(trace.action[:, 0]), np.broadcast_to(a0, (n, 2)))
    c_s = np.asarray(trace.c_s[:, 0])
    for alpha in ALPHAS:
        exact = np.asarray(W.exact_rejection_probability(PRIOR, x0, a0, alpha), np.float64)
        observed = (c_s >= float(surprise.z_critical(alpha))).mean(axis=0)
        tol = 4 * np.sqrt(exact * (1 - exact) / n) + 1e-12
        np.testing.assert_array_less(np.abs(observed - exact), tol + 1e-9)
    # The discreteness: D's two outcomes have C_S = 0.71 / 1.41, never rejected at 0.05 but
    # with probability 1/3 at 0.2; HA is never rejected.
    level = functools.partial(W.exact_rejection_probability, PRIOR, x0, a0)
    np.testing.assert_allclose(level(0.05), [0, 0, 0.01, 0.1], atol=1e-6)
    np.testing.assert_allclose(level(0.2)[0], 1 / 3, atol=1e-6)
    # Latent events at step 0 likewise (the only one is BT' = 1, utility -10 - E).
    meu = trace.meu[0, 0]
    p_event = float(W.exact_latent_probability(PRIOR, x0, a0, meu, RP.detect_threshold))
    rate = float(np.mean(np.asarray(trace.latent[:, 0])))
    assert abs(rate - p_event) <= 4 * np.sqrt(p_event * (1 - p_event) / n)


def test_all_step_rejections_match_the_sum_of_exact_levels():
    """World = model, every active step of an epoch: the number of rejections of each variable
    equals sum_t p_t (p_t the exact level at the visited (x_t, a_t)) within 4 sqrt(sum p(1-p))."""
    n, t_max = 2000, 30
    trace, _ = batched_rollout(t_max)(keys(1, n), PRIOR, H0)
    act = np.asarray(trace.active)
    for alpha in (0.05, 0.2):
        level = functools.partial(W.exact_rejection_probability, PRIOR, alpha=alpha)
        levels = jax.vmap(jax.vmap(level))(trace.x, trace.action)
        p = np.asarray(levels, np.float64)[act]  # (n_active, 4)
        observed = (np.asarray(trace.c_s)[act] >= float(surprise.z_critical(alpha))).sum(axis=0)
        expected, sd = p.sum(axis=0), np.sqrt((p * (1 - p)).sum(axis=0))
        np.testing.assert_array_less(np.abs(observed - expected), 4 * sd + 1e-6)
    # rollout's own reject flag is the same test at the configured alpha, masked by active.
    np.testing.assert_array_equal(np.asarray(trace.reject),
                                  (np.asarray(trace.c_s) >= float(surprise.z_critical(0.05)))
                                  & act[..., None])


def test_pooled_statistic_h0_fixed_number_of_steps():
    """World = model, a fixed number of steps (episodic=False): Z_X = sum_t s_t / sqrt(n) has
    mean 0 and variance equal to the share of steps whose predictive is non-degenerate (the s_t
    are martingale differences of conditional variance 1, or 0 for a point-mass/uniform P_t).
    Tolerance: 4 standard errors (sample SE of the mean and of the variance)."""
    n, t_max = 8000, 25
    trace, _ = batched_rollout(t_max, False)(keys(2, n), PRIOR, H0)
    assert bool(jnp.all(trace.active))
    z = np.asarray(jax.vmap(detection.pooled_statistics)(trace.s, trace.active), np.float64)
    assert np.all(np.isfinite(z))
    mean, var = z.mean(axis=0), z.var(axis=0)
    np.testing.assert_array_less(np.abs(mean), 4 * z.std(axis=0) / np.sqrt(n) + 1e-9)

    def non_degenerate(x, a):
        marginals = ddn.predictive(PRIOR, x, a)
        return jnp.stack([surprise.information_dispersion(p) > 1e-9 for p in marginals])

    share = np.asarray(jax.vmap(jax.vmap(non_degenerate))(trace.x, trace.action)).mean(axis=(0, 1))
    m4 = ((z - mean) ** 4).mean(axis=0)
    np.testing.assert_array_less(np.abs(var - share), 4 * np.sqrt((m4 - var**2) / n))
    # BT and TVF never have a degenerate predictive, so their variance is 1 (checked just above).
    np.testing.assert_allclose(share[[2, 3]], 1.0)
    # HA is a point mass whenever the agent stands still at D = 0 (SF = 0, SA = 5): var < 1.
    assert var[1] < 0.5


def test_pooled_statistic_h0_over_active_steps_of_an_episode():
    """World = model, events = all active steps of an episode (the epoch ends at D' = 0 and
    TVF' = 1). BT, untouched by the stopping rule, has mean 0 and variance 1 (4 SE / 0.1). TVF is
    biased upward by optional stopping: every episode that ends does so with a surprising TVF' = 1
    (s = +3 from TVF = 0), and the 1/sqrt(n) weight favours the short episodes."""
    n, t_max = 8000, 30
    trace, _ = batched_rollout(t_max)(keys(3, n), PRIOR, H0)
    z = np.asarray(jax.vmap(detection.pooled_statistics)(trace.s, trace.active), np.float64)
    assert np.all(np.isfinite(z))
    se = z.std(axis=0) / np.sqrt(n)
    assert abs(z[:, 2].mean()) < 4 * se[2]
    bt = z[:, 2] - z[:, 2].mean()
    se_var = np.sqrt(((bt**4).mean() - bt.var() ** 2) / n)  # heavy tail: s = 9.95 w.p. 0.01
    assert abs(bt.var() - 1.0) < 4 * se_var
    assert z[:, 3].mean() > 0.2  # documented optional-stopping bias (docs/validity.md)


# ------------------------------------------------------------------- H1: detection and EM


@functools.cache
def strong_latent_run(switch: str):
    """Effect 1 on children = parents = {BT, D}: 300 seeds, 30 steps, hard EM with the true mask."""
    w = W.world_from_settings(1.0, ("BT", "D"), ("BT", "D"), switch=switch)
    trace, latent_l = batched_rollout(30)(keys(4, 300), PRIOR, w)
    mask = w.truth.children
    params = em.EMParams(jnp.asarray(1.0), jnp.asarray(1e-6))

    def fit(key, tr):
        return em.fit(key, PRIOR, epoch.trace_transitions(tr), mask, mask, params)[0]

    learned = jax.jit(jax.vmap(fit))(keys(5, 300), trace)
    err = jax.vmap(W.child_cpt_error, in_axes=(0, None, None, 0, 0, 0, None))
    err_em = np.asarray(err(learned, w.truth, mask, trace.x, trace.action, trace.active, 1))
    err_prior = np.asarray(jax.vmap(W.child_cpt_error, in_axes=(None, None, None, 0, 0, 0, None))(
        PRIOR, w.truth, mask, trace.x, trace.action, trace.active, 0))

    def related(test):
        fn = functools.partial(detection.related_variables, alpha=0.05, test=test)
        return np.asarray(jax.vmap(fn)(trace.reject, trace.s, trace.latent))

    return dict(trace=trace, latent_l=np.asarray(latent_l), err_em=err_em, err_prior=err_prior,
                per_step=related("per_step"), pooled=related("pooled"))


def test_strong_latent_is_detected_and_learned():
    run = strong_latent_run("least_likely")
    trace = run["trace"]
    assert run["latent_l"].any(axis=1).mean() > 0.7  # L = 1 occurs in most epochs (0.83)
    detected = np.asarray(trace.latent).any(axis=1)
    assert detected.mean() > 0.75  # 0.85, vs ~0.1 under H0 (see the size study)
    # Hard EM with the true mask: HV = 1 child columns closer to the L = 1 truth than the prior.
    assert run["err_em"].mean() < 0.85 * run["err_prior"].mean()
    assert (run["err_em"] < run["err_prior"]).mean() > 0.75  # 0.84
    # Related set: observed 0.61 (per-step) and 0.69 (pooled) exact recoveries of {BT, D} in this
    # run; the misses are seeds without a latent event (15 %) or with TVF related too (22 %).
    truth = np.array([True, False, True, False])
    assert (run["per_step"] == truth).all(axis=1).mean() > 0.5
    assert (run["pooled"] == truth).all(axis=1).mean() > 0.6
    assert run["per_step"][:, 2].mean() > 0.75 and run["per_step"][:, 0].mean() > 0.75


def test_blocked_latent_relates_bt_but_not_d_per_step():
    """Detour-inspired switch (D' = D, BT' = 1): BT is related in most seeds but D, whose prior
    columns put (q, 1 - q) = (SF/6, 1 - SF/6) on {D-1, D}, is never rejected per-step (C_S of
    'no progress' is at most sqrt(2) < 1.96 for SF = 4); the pooled test recovers {BT, D} in
    ~30 %."""
    run = strong_latent_run("blocked")
    truth = np.array([True, False, True, False])
    assert run["per_step"][:, 2].mean() > 0.75  # 0.85
    assert run["per_step"][:, 0].mean() < 0.02  # 0.0
    assert 0.15 < (run["pooled"] == truth).all(axis=1).mean() < 0.5  # 0.29
    assert run["err_em"].mean() < run["err_prior"].mean()


# --------------------------------------------------------------------------- mechanics


def test_jit_vmap_masks_and_finiteness():
    w = W.world_from_settings(0.5, ("D", "HA"), ("D", "HA"))
    ks = keys(6, 64)
    trace, latent_l = batched_rollout(30)(ks, PRIOR, w)
    for name, leaf in trace._asdict().items():
        assert np.all(np.isfinite(np.asarray(leaf, np.float64))), name
    act, reached = np.asarray(trace.active), np.asarray(trace.reached)
    x, xn = np.asarray(trace.x), np.asarray(trace.x_next)
    # An epoch ends at the first D' = 0 and TVF' = 1; later steps are inactive and frozen.
    end = (xn[..., 0] == 0) & (xn[..., 3] == 1) & act
    np.testing.assert_array_equal(reached, np.cumsum(end, axis=1) > 0)
    np.testing.assert_array_equal(act[:, 1:], ~reached[:, :-1])
    np.testing.assert_array_equal(x[:, 1:], xn[:, :-1])
    np.testing.assert_array_equal(xn[~act], x[~act])
    assert not np.asarray(trace.latent)[~act].any() and not np.asarray(latent_l)[~act].any()
    assert not np.asarray(trace.bumped).any() and not np.asarray(trace.pos).any()
    # jit(vmap) equals the plain function on one seed.
    one = rollout.rollout(ks[3], W.ModelWorld(), w, PRIOR, RP, 30)
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(jax.tree.map(lambda v: v[3], trace)),
                    strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-6)
    # L is drawn only in active cells of its CPT (D in {1, 2}, HA in {4, 5, 6}).
    lat = np.asarray(latent_l)
    assert lat.any()
    assert np.isin(x[lat][:, 0], [1, 2]).all() and np.isin(x[lat][:, 1], [4, 5, 6]).all()
