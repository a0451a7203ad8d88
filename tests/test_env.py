"""Tests of the detour environment (SPEC §1): restrictors, observations, purity and batching."""

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from acslwl_jax.model import env, spaces

KEY = jax.random.key(0)
P = env.EnvParams()
P_FREE = env.make_env_params(barrier=False)

step_j = jax.jit(env.step)
observe_j = jax.jit(env.observe)
impact_j = jax.jit(env.barrier_impact)


@pytest.fixture(autouse=True)
def _debug_nans():
    with jax.debug_nans(True):
        yield


def state_at(x, y, done=False, bumps=0, t=0):
    return env.EnvState(
        pos=jnp.asarray([x, y], jnp.result_type(float)),
        t=jnp.asarray(t, jnp.int32),
        done=jnp.asarray(done),
        bumps=jnp.asarray(bumps, jnp.int32),
    )


def do(state, sf, sa, params=P):
    return step_j(KEY, state, jnp.asarray([sf, sa], jnp.result_type(float)), params)


def boxes64(params):
    """Minkowski boxes in float64 NumPy (the oracle's view of the spikes)."""
    lo, hi = env.spike_boxes(params)
    return np.asarray(lo, np.float64), np.asarray(hi, np.float64)


def overlap_depth(points, lo, hi):
    """For centres ``(..., 2)``: the largest over spikes of the smaller per-axis penetration."""
    pts = np.asarray(points, np.float64)[..., None, :]  # (..., 1, 2)
    pen = np.minimum(pts - lo, hi - pts)  # (..., K, 2), > 0 on both axes = inside the open box
    return np.max(np.min(pen, axis=-1), axis=-1)


LO, HI = boxes64(P)


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


def test_default_params_equal_constructor_and_spec_geometry():
    a, b = env.EnvParams(), env.make_env_params()
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert x.dtype == y.dtype == jnp.result_type(float)
    assert P.num_spikes == 28 and P.spikes.shape == (28, 4) and P.spike_centres.shape == (28, 2)
    ys = 1.5 + 0.5 * np.arange(28)
    np.testing.assert_allclose(P.spike_centres, np.stack([np.full(28, 4.5), ys], 1))
    expected = np.stack([np.full(28, 4.25), ys, np.full(28, 4.75), ys], 1)
    np.testing.assert_allclose(P.spikes, expected)
    assert float(P.barrier) == 1.0 and float(P_FREE.barrier) == 0.0
    assert P_FREE.spikes.shape == P.spikes.shape  # same static shape with and without the fence


def test_spike_count_includes_end_within_tolerance():
    spikes, centres = env.spike_geometry((4.5, 1.5), (4.5, 15.0), 0.3, 0.5)
    assert len(centres) == 46 and abs(centres[-1, 1] - 15.0) < 1e-9
    spikes, centres = env.spike_geometry((4.5, 1.5), (4.5, 15.0), 0.4, 0.5)
    assert len(centres) == 34 and centres[-1, 1] < 15.0


def test_horizontal_barrier_has_vertical_spikes_and_blocks():
    p = env.make_env_params(barrier_start=(1.0, 5.0), barrier_end=(9.0, 5.0),
                            orientation=math.pi / 2)
    assert p.num_spikes == 17
    np.testing.assert_allclose(p.spikes[:, 0], p.spikes[:, 2])
    np.testing.assert_allclose(p.spikes[:, 1], 4.75)
    np.testing.assert_allclose(p.spikes[:, 3], 5.25)
    s, info = do(state_at(3.0, 2.0), 2.5, 0.0, p)  # facing +y: forward hits the fence
    np.testing.assert_allclose(s.pos, [3.0, 4.375], atol=1e-6)
    assert bool(info.bumped_forward)


@pytest.mark.parametrize("end", [(5.0, 15.0), (4.5, 1.5)])
def test_non_axis_aligned_or_empty_barrier_is_rejected(end):
    with pytest.raises(ValueError, match="env.barrier_start"):
        env.make_env_params(barrier_end=end)
    with pytest.raises(ValueError, match="env.barrier_end"):
        env.make_env_params(barrier_end=end)


def test_bad_gap_is_rejected():
    with pytest.raises(ValueError, match="env.spike_gap"):
        env.make_env_params(spike_gap=0.0)


# --------------------------------------------------------------------------------------------
# Hand-scripted trajectories (exact positions)
# --------------------------------------------------------------------------------------------


def test_reset():
    s = env.reset(KEY, P)
    np.testing.assert_array_equal(s.pos, [1.0, 7.5])
    assert int(s.t) == 0 and not bool(s.done) and int(s.bumps) == 0
    assert s.t.dtype == jnp.int32 and s.bumps.dtype == jnp.int32 and s.done.dtype == jnp.bool_


def test_forward_to_the_fence_then_slide_along_it():
    s = env.reset(KEY, P)
    s, info = do(s, 2.5, 0.0)
    np.testing.assert_array_equal(s.pos, [3.5, 7.5])
    assert not bool(info.bumped) and int(s.bumps) == 0 and int(s.t) == 1
    np.testing.assert_allclose(info.executed, [2.5, 0.0])

    s, info = do(s, 2.5, 0.0)  # first contact at x = 4.5 - 0.25 - 0.375
    np.testing.assert_array_equal(s.pos, [3.875, 7.5])
    assert bool(info.bumped) and bool(info.bumped_forward) and not bool(info.bumped_aside)
    assert int(s.bumps) == 1 and int(s.t) == 2
    np.testing.assert_allclose(info.executed, [0.375, 0.0], atol=1e-6)

    s, info = do(s, 2.5, 0.0)  # pressed against the fence: no move, still a bump
    np.testing.assert_array_equal(s.pos, [3.875, 7.5])
    assert bool(info.bumped) and int(s.bumps) == 2
    np.testing.assert_array_equal(info.executed, [0.0, 0.0])

    s, info = do(s, 0.0, 2.5)  # slide toward -y along the fence: free
    np.testing.assert_array_equal(s.pos, [3.875, 5.0])
    assert not bool(info.bumped) and int(s.bumps) == 2
    s, info = do(s, 0.0, -2.0)  # and back toward +y
    np.testing.assert_array_equal(s.pos, [3.875, 7.0])
    assert not bool(info.bumped)
    s, info = do(s, 0.0, 2.5)  # forward and aside in one step: SF bumps (no move), SA slides
    s, info = do(s, 2.5, 2.5)
    np.testing.assert_array_equal(s.pos, [3.875, 2.0])
    assert bool(info.bumped_forward) and not bool(info.bumped_aside) and int(s.bumps) == 3


@pytest.mark.parametrize(
    "y, bumped, x_end",
    [(1.0, False, 5.5), (1.125, False, 5.5), (1.2, True, 3.875), (0.0, False, 5.5)],
)
def test_open_end_of_the_fence(y, bumped, x_end):
    s, info = do(state_at(3.0, y), 2.5, 0.0)
    np.testing.assert_array_equal(s.pos, np.asarray([x_end, y], s.pos.dtype))
    assert bool(info.bumped) == bumped and int(s.bumps) == int(bumped)


def test_detour_around_the_fence_end_and_up_the_far_side():
    s = state_at(3.875, 2.0)
    s, info = do(s, 0.0, 1.0)  # down to y = 1.0, below the fence end
    np.testing.assert_array_equal(s.pos, [3.875, 1.0])
    s, info = do(s, 2.5, 0.0)
    np.testing.assert_array_equal(s.pos, [6.375, 1.0])
    s, info = do(s, 0.0, -2.5)  # up along the far side
    np.testing.assert_array_equal(s.pos, [6.375, 3.5])
    assert int(s.bumps) == 0


def test_barrier_impact_other_axes_and_diagonals():
    new, frac, bumped = impact_j(jnp.asarray([4.5, 0.5]), jnp.asarray([0.0, 1.0]), P)
    np.testing.assert_array_equal(new, [4.5, 1.125])  # stopped under the fence's end
    assert bool(bumped) and abs(float(frac) - 0.625) < 1e-6
    new, frac, bumped = impact_j(jnp.asarray([3.5, 7.5]), jnp.asarray([1.0, 1.0]), P)
    np.testing.assert_allclose(new, [3.875, 7.875], atol=1e-6)
    assert new[0] == 3.875 and bool(bumped)
    new, frac, bumped = impact_j(jnp.asarray([6.0, 7.5]), jnp.asarray([-2.5, 0.0]), P)
    np.testing.assert_array_equal(new, [5.125, 7.5])  # from the target side
    new, frac, bumped = impact_j(jnp.asarray([3.5, 7.5]), jnp.asarray([0.0, 0.0]), P)
    np.testing.assert_array_equal(new, [3.5, 7.5])
    assert not bool(bumped) and float(frac) == 1.0
    new, frac, bumped = impact_j(jnp.asarray([3.875, 7.5]), jnp.asarray([-1.0, 0.0]), P)
    np.testing.assert_array_equal(new, [2.875, 7.5])  # moving away from a touched face
    assert not bool(bumped)
    new, frac, bumped = impact_j(jnp.asarray([3.0, 1.0]), jnp.asarray([2.0, 0.5]), P)
    assert bool(bumped) and float(frac) < 1.0  # a diagonal that clips the fence's first spike


@pytest.mark.skipif(jnp.result_type(float) != jnp.float32, reason="a float32 round-off case")
def test_round_off_guard_catches_an_end_point_just_inside():
    # float32: the entry time (lo - p) / d rounds to 1, yet p + d rounds past the face.
    p, d, lo = np.float32(-2.932309), np.float32(6.807309), np.float32(3.875)
    assert (lo - p) / d >= 1 and p + d > lo  # the premise of this test
    new, frac, bumped = impact_j(jnp.asarray([p, 7.5], jnp.float32),
                                 jnp.asarray([d, 0.0], jnp.float32), P)
    assert bool(bumped) and float(new[0]) == 3.875


def test_barrier_free_world_never_bumps():
    s, info = do(state_at(3.5, 7.5), 2.5, 0.0, P_FREE)
    np.testing.assert_array_equal(s.pos, [6.0, 7.5])
    assert not bool(info.bumped) and int(s.bumps) == 0


def test_orientation_rotates_both_components():
    p = env.make_env_params(orientation=math.pi / 2)  # facing +y: aside (+) moves toward +x
    s, info = do(state_at(1.0, 7.5), 1.0, 0.0, p)
    np.testing.assert_allclose(s.pos, [1.0, 8.5], atol=1e-6)
    s, info = do(s, 0.0, 1.0, p)
    np.testing.assert_allclose(s.pos, [2.0, 8.5], atol=1e-6)


# --------------------------------------------------------------------------------------------
# MapBounds
# --------------------------------------------------------------------------------------------


def test_map_bounds_skips_only_the_offending_component():
    s, info = do(state_at(1.0, 0.5), 1.0, 2.5)  # aside toward -y would leave the arena
    np.testing.assert_array_equal(s.pos, [2.0, 0.5])
    assert bool(info.skipped_aside) and not bool(info.skipped_forward)
    np.testing.assert_allclose(info.executed, [1.0, 0.0])
    s, info = do(state_at(1.0, 0.5), 0.0, 2.5)
    np.testing.assert_array_equal(s.pos, [1.0, 0.5])
    assert bool(info.skipped_aside)

    s, info = do(state_at(9.0, 3.0), 2.5, 0.0)  # x = 11.5 > width
    np.testing.assert_array_equal(s.pos, [9.0, 3.0])
    assert bool(info.skipped_forward) and not bool(info.skipped_aside)
    s, info = do(state_at(9.0, 3.0), 2.5, -1.0)  # forward skipped, aside still executes
    np.testing.assert_array_equal(s.pos, [9.0, 4.0])

    s, info = do(state_at(9.0, 3.0), 1.0, 0.0)  # the bound itself is inside
    np.testing.assert_array_equal(s.pos, [10.0, 3.0])
    assert not bool(info.skipped_forward)
    s, info = do(state_at(7.0, 2.5), 0.0, 2.5)  # y = 0 is inside
    np.testing.assert_array_equal(s.pos, [7.0, 0.0])
    assert not bool(info.skipped_aside)


def test_map_bounds_function():
    out, skipped = env.map_bounds(jnp.asarray([1.0, 1.0]), jnp.asarray([1.0, -0.1]), P)
    np.testing.assert_array_equal(out, [1.0, 1.0])
    assert bool(skipped)
    out, skipped = env.map_bounds(jnp.asarray([1.0, 1.0]), jnp.asarray([10.0, 15.0]), P)
    np.testing.assert_array_equal(out, [10.0, 15.0])
    assert not bool(skipped)


# --------------------------------------------------------------------------------------------
# Observations
# --------------------------------------------------------------------------------------------


def test_observation_at_start():
    o = observe_j(env.reset(KEY, P), P)
    assert float(o.depth) == 9.0 and float(o.heading) == 0.0
    assert int(o.tactile) == 0 and int(o.visual) == 0
    assert o.tactile.dtype == jnp.int32 and o.visual.dtype == jnp.int32


@pytest.mark.parametrize(
    "x, y, bt",
    [(3.0, 7.5, 1), (2.5, 7.5, 1), (2.4, 7.5, 0), (1.0, 7.5, 0), (3.0, 0.0, 1), (2.0, 0.0, 0),
     (6.5, 14.0, 1), (6.6, 14.0, 0), (4.5, 17.0, 1)],
)
def test_barrier_tactile(x, y, bt):
    assert int(observe_j(state_at(x, y), P).tactile) == bt
    assert int(observe_j(state_at(x, y), P_FREE).tactile) == 0


def test_heading_and_visual_field():
    o = observe_j(state_at(9.0, 7.0), P)
    np.testing.assert_allclose(o.depth, math.sqrt(1.25), rtol=1e-6)
    np.testing.assert_allclose(o.heading, math.atan2(0.5, 1.0), rtol=1e-6)
    assert int(o.visual) == 1
    o = observe_j(state_at(10.0, 5.0), P)  # straight up, D = 2.5 > 2: not in the visual field
    np.testing.assert_allclose(o.heading, math.pi / 2, rtol=1e-6)
    assert int(o.visual) == 0
    o = observe_j(state_at(5.0, 7.5), P)  # D = 5: too far
    assert int(o.visual) == 0
    facing_away = env.make_env_params(orientation=math.pi)
    o = observe_j(state_at(9.0, 7.5), facing_away)  # target behind: |HA| = pi
    np.testing.assert_allclose(abs(float(o.heading)), math.pi, rtol=1e-6)
    assert int(o.visual) == 0
    p = env.make_env_params(orientation=1.5 * math.pi)  # HA = -3pi/2 wrapped to pi/2
    o = observe_j(state_at(9.0, 7.5), p)
    np.testing.assert_allclose(o.heading, math.pi / 2, rtol=1e-6)
    o = observe_j(state_at(10.0, 7.5), P)  # at the target: D = 0, HA = 0, no NaN
    assert float(o.depth) == 0.0 and float(o.heading) == 0.0 and int(o.visual) == 1


def test_wrap_angle():
    x = jnp.asarray([0.0, math.pi, -math.pi, 3 * math.pi / 2, -3 * math.pi / 2, 7.0])
    np.testing.assert_allclose(
        env.wrap_angle(x), [0.0, math.pi, -math.pi, -math.pi / 2, math.pi / 2, 7.0 - 2 * math.pi],
        atol=1e-6)


# --------------------------------------------------------------------------------------------
# Episode end
# --------------------------------------------------------------------------------------------


def test_reaching_the_target_then_done_is_a_no_op():
    s, info = do(state_at(8.0, 7.5), 1.6, 0.0)
    np.testing.assert_allclose(s.pos, [9.6, 7.5], atol=1e-6)
    assert bool(info.reached) and bool(s.done) and int(s.t) == 1
    s2, info2 = do(s, 2.5, -2.5)
    np.testing.assert_array_equal(s2.pos, s.pos)
    assert bool(s2.done) and int(s2.t) == int(s.t) and int(s2.bumps) == int(s.bumps)
    assert not any(bool(f) for f in info2[:6])
    np.testing.assert_array_equal(info2.executed, [0.0, 0.0])
    # a done state pressed against the fence: no move and no bump counted
    s3, info3 = do(state_at(3.875, 7.5, done=True, bumps=4, t=9), 2.5, 1.0)
    np.testing.assert_array_equal(s3.pos, [3.875, 7.5])
    assert int(s3.bumps) == 4 and int(s3.t) == 9 and not bool(info3.bumped)


# --------------------------------------------------------------------------------------------
# Properties
# --------------------------------------------------------------------------------------------


@jax.jit
def rollout(pos0, actions, params):
    """Positions (T+1, 2) and bump flags (T,) of a scripted action sequence (T, 2)."""
    s0 = env.EnvState(pos0, jnp.zeros((), jnp.int32), jnp.zeros((), bool),
                      jnp.zeros((), jnp.int32))

    def body(s, a):
        s2, info = env.step(KEY, s, a, params)
        return s2, (s2.pos, info.bumped)

    s_end, (pos, bumped) = jax.lax.scan(body, s0, actions)
    return jnp.concatenate([pos0[None], pos]), bumped, s_end


coord_x = st.one_of(st.floats(0.0, 10.0), st.sampled_from([3.875, 5.125, 4.5, 0.0, 10.0]))
coord_y = st.one_of(st.floats(0.0, 15.0), st.sampled_from([1.125, 1.0, 0.75, 15.0, 7.5]))
actions_st = st.lists(st.tuples(st.floats(0.0, 2.5), st.floats(-2.5, 2.5)), min_size=20,
                      max_size=20)
orientation_st = st.one_of(st.just(0.0), st.floats(-math.pi, math.pi))


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(x=coord_x, y=coord_y, actions=actions_st, a=orientation_st)
def test_never_overlaps_a_spike_nor_leaves_the_arena(x, y, actions, a):
    assume(overlap_depth([x, y], LO, HI) <= 0.0)
    params = env.make_env_params(orientation=a)
    dtype = jnp.result_type(float)
    pos, bumped, s_end = rollout(jnp.asarray([x, y], dtype), jnp.asarray(actions, dtype), params)
    pos = np.asarray(pos, np.float64)
    assert np.all(np.isfinite(pos))
    assert np.all(overlap_depth(pos, LO, HI) <= 1e-6), pos
    assert np.all((pos >= 0.0) & (pos[:, 0] <= 10.0)[:, None] & (pos[:, 1] <= 15.0)[:, None])
    assert int(s_end.bumps) == int(np.sum(np.asarray(bumped)))


def _oracle_cases(n, seed=1):
    """Random moves near the fence: generic, axis-aligned, and starting on a face."""
    rng = np.random.default_rng(seed)
    pos = np.stack([rng.uniform(2.0, 7.0, n), rng.uniform(-0.5, 15.5, n)], 1)
    kind = rng.integers(0, 3, n)
    pos[kind == 2, 0] = rng.choice([3.875, 5.125], int(np.sum(kind == 2)))
    ang = rng.uniform(-math.pi, math.pi, n)
    length = rng.uniform(0.0, 3.0, n)
    disp = length[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    axis = rng.integers(0, 2, n)
    aligned = kind >= 1
    disp[aligned, axis[aligned]] = 0.0
    ok = overlap_depth(pos, LO, HI) <= 0.0
    return pos[ok], disp[ok]


def test_barrier_impact_matches_a_sampling_oracle():
    pos, disp = _oracle_cases(2000)
    dtype = jnp.result_type(float)
    new, frac, bumped = jax.jit(jax.vmap(env.barrier_impact, in_axes=(0, 0, None)))(
        jnp.asarray(pos, dtype), jnp.asarray(disp, dtype), P)
    new, frac = np.asarray(new, np.float64), np.asarray(frac, np.float64)
    bumped = np.asarray(bumped)
    p, d = np.asarray(pos, np.float32).astype(np.float64), np.asarray(disp, np.float32)
    ts = np.linspace(0.0, 1.0, 1001)
    for c in range(0, len(p), 200):  # chunks keep the (n, samples, K, 2) arrays small
        sl = slice(c, c + 200)
        pc, dc, fc, bc = p[sl], d[sl].astype(np.float64), frac[sl], bumped[sl]
        assert np.all(overlap_depth(new[sl], LO, HI) <= 1e-6)
        deep = overlap_depth(pc[:, None] + ts[None, :, None] * dc[:, None], LO, HI) > 1e-5
        # unobstructed moves go all the way and their path never penetrates a spike
        assert np.all(fc[~bc] == 1.0) and not np.any(deep[~bc])
        np.testing.assert_allclose(new[sl][~bc], (pc + dc)[~bc], atol=1e-6)
        # bumped moves: the path up to the contact never penetrates ...
        assert np.all((fc[bc] >= 0.0) & (fc[bc] < 1.0 + 1e-9))
        assert not np.any(deep[bc] & (ts[None, :] <= fc[bc, None] - 1e-5))
        # ... and just beyond it does (the move was not shortened more than necessary)
        s_ahead = np.minimum(fc[bc, None] + np.linspace(0.0, 0.01, 201)[None, 1:], 1.0)
        ahead = pc[bc, None] + s_ahead[..., None] * dc[bc, None]
        assert np.all(np.any(overlap_depth(ahead, LO, HI) > 0.0, axis=1))
        np.testing.assert_allclose(new[sl][bc], pc[bc] + fc[bc, None] * dc[bc], atol=2e-6)
    assert np.sum(bumped) > 100  # the cases exercise the fence


# --------------------------------------------------------------------------------------------
# jit, vmap, compile-once, x64
# --------------------------------------------------------------------------------------------


def test_jit_equals_no_jit():
    rng = np.random.default_rng(3)
    acts = np.stack([rng.uniform(0, 2.5, 25), rng.uniform(-2.5, 2.5, 25)], 1).astype(np.float32)
    s_eager = s_jit = env.reset(KEY, P)
    for a in acts:
        s_eager, i_eager = env.step(KEY, s_eager, jnp.asarray(a), P)
        s_jit, i_jit = step_j(KEY, s_jit, jnp.asarray(a), P)
        np.testing.assert_allclose(s_eager.pos, s_jit.pos, atol=1e-6)
        for f_eager, f_jit in zip(i_eager[:6], i_jit[:6], strict=True):
            assert bool(f_eager) == bool(f_jit)
        o_eager, o_jit = env.observe(s_eager, P), observe_j(s_jit, P)
        assert int(o_eager.tactile) == int(o_jit.tactile)
        np.testing.assert_allclose(o_eager.depth, o_jit.depth, rtol=1e-6)
    assert int(s_eager.bumps) == int(s_jit.bumps) and int(s_eager.t) == int(s_jit.t)


def test_vmapped_step_compiles_once():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def batched(keys, states, actions, params):
        return jax.vmap(env.step, in_axes=(0, 0, 0, None))(keys, states, actions, params)

    n = 8
    keys = jax.random.split(KEY, n)
    states = jax.vmap(env.reset, in_axes=(0, None))(keys, P)
    for i in range(4):
        acts = jax.random.uniform(jax.random.fold_in(KEY, i), (n, 2), minval=0.0, maxval=2.5)
        params = env.make_env_params(width=10.0 + i, barrier=i % 2 == 0)  # new values, same shapes
        states, info = batched(keys, states, acts, params)
    assert states.pos.shape == (n, 2) and info.executed.shape == (n, 2)


def test_vmap_over_64_seeds():
    n, t_max = 64, 30

    @jax.jit
    def run(key):
        def body(s, k):
            key_cat, key_val = jax.random.split(k)
            cat = jax.random.randint(key_cat, (2,), 0, jnp.asarray([spaces.N_SF, spaces.N_SA]))
            s2, info = env.step(k, s, spaces.action_to_continuous(key_val, cat), P)
            return s2, s2.pos

        s0 = env.reset(key, P)
        return jax.lax.scan(body, s0, jax.random.split(key, t_max))

    s_end, pos = jax.vmap(run)(jax.random.split(KEY, n))
    assert pos.shape == (n, t_max, 2) and s_end.t.shape == (n,)
    pos = np.asarray(pos, np.float64)
    assert np.all(overlap_depth(pos, LO, HI) <= 1e-6)
    assert np.all((pos >= 0) & (pos <= np.array([10.0, 15.0])))
    assert np.all((np.asarray(s_end.t) == t_max) | np.asarray(s_end.done))
    assert len({tuple(p) for p in pos[:, -1]}) > 1  # seeds differ
    assert int(jnp.max(s_end.bumps)) > 0  # random walks from the start do reach the fence


def test_vmap_over_params_barrier_flag():
    both = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), P, P_FREE)
    s, info = jax.vmap(env.step, in_axes=(None, None, None, 0))(
        KEY, state_at(3.5, 7.5), jnp.asarray([2.5, 0.0]), both)
    np.testing.assert_array_equal(s.pos, [[3.875, 7.5], [6.0, 7.5]])
    np.testing.assert_array_equal(info.bumped, [True, False])


def test_works_under_x64():
    with jax.enable_x64(True):
        p = env.make_env_params()
        assert p.spikes.dtype == jnp.float64
        s = env.reset(KEY, p)
        for _ in range(2):
            s, info = env.step(KEY, s, jnp.asarray([2.5, 0.0]), p)
        assert s.pos.dtype == jnp.float64 and s.t.dtype == jnp.int32
        np.testing.assert_array_equal(s.pos, [3.875, 7.5])
        s, info = env.step(KEY, s, jnp.asarray([0.0, 2.5]), p)
        np.testing.assert_array_equal(s.pos, [3.875, 5.0])
        assert not bool(info.bumped) and int(s.bumps) == 1


def test_map_bounds_clip_variant_stops_at_the_wall():
    """env.map_bounds=clip (a named variant, not the default) stops a move at the arena edge."""
    clip = env.make_env_params(map_bounds="clip")
    state = env.reset(jax.random.PRNGKey(0), clip)._replace(pos=jnp.asarray([9.0, 7.5]))
    new, info = env.step(jax.random.PRNGKey(1), state, jnp.asarray([2.5, 0.0]), clip)
    np.testing.assert_allclose(np.asarray(new.pos), [10.0, 7.5], atol=1e-6)
    assert bool(info.skipped_forward)
    skip_state, _ = env.step(jax.random.PRNGKey(1), state, jnp.asarray([2.5, 0.0]), env.EnvParams())
    np.testing.assert_allclose(np.asarray(skip_state.pos), [9.0, 7.5], atol=1e-6)
    with pytest.raises(ValueError, match="env.map_bounds"):
        env.make_env_params(map_bounds="wrap")


# --------------------------------------------------------------------------------------------
# The fence as one box (spike_gap < agent_side)


def _one_box_cases(n, seed, params=P):
    """Random moves at and around the fence: free starts, starts on a face (as after a bump),
    axis-aligned, diagonal and zero moves, lengths up to the largest step (2.5)."""
    rng = np.random.default_rng(seed)
    lo, hi = (b.min(0) if i == 0 else b.max(0) for i, b in enumerate(boxes64(params)))
    pos = np.stack([rng.uniform(lo[0] - 3, hi[0] + 3, n), rng.uniform(lo[1] - 2, hi[1] + 1, n)], -1)
    face = rng.random(n) < 0.3  # start exactly on a face of the union (x faces) or an end (y)
    which = rng.integers(0, 4, n)
    pos[face & (which == 0), 0] = lo[0]
    pos[face & (which == 1), 0] = hi[0]
    pos[face & (which == 2), 1] = lo[1]
    pos[face & (which == 3), 1] = hi[1]
    disp = rng.uniform(-2.5, 2.5, (n, 2))
    axis = rng.integers(0, 3, n)  # 0: x only, 1: y only, 2: diagonal
    disp[axis == 0, 1] = 0.0
    disp[axis == 1, 0] = 0.0
    disp[rng.random(n) < 0.02] = 0.0
    return pos, disp


@pytest.mark.parametrize("params", [P, env.make_env_params(agent_side=0.6, spike_gap=0.25,
                                                           barrier_start=(3.0, 2.0), barrier_end=(3.0, 12.0))],
                         ids=["paper", "denser"])
def test_one_box_fence_equals_the_spike_loop_on_random_moves(params):
    assert params.one_box
    spikes = dataclasses.replace(params, one_box=False)
    impact = jax.jit(jax.vmap(env.barrier_impact, in_axes=(0, 0, None)))
    dtype = jnp.result_type(float)
    for seed in range(3):
        pos, disp = _one_box_cases(20_000, seed, params)
        pos, disp = jnp.asarray(pos, dtype), jnp.asarray(disp, dtype)
        box = impact(pos, disp, params)
        loop = impact(pos, disp, spikes)
        assert np.asarray(loop[2]).mean() > 0.2  # many moves do hit the fence
        for a, b in zip(box, loop, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The same through whole steps of the environment from states on and near the fence.
    step = jax.jit(jax.vmap(env.step, in_axes=(None, 0, 0, None)))
    pos, disp = _one_box_cases(5_000, 7, params)
    states = jax.vmap(lambda p: env.EnvState(p, jnp.int32(0), jnp.bool_(False), jnp.int32(0)))(
        jnp.asarray(pos, dtype))
    actions = jnp.asarray(np.stack([np.abs(disp[:, 0]), disp[:, 1]], -1), dtype)  # (s_f >= 0, s_a)
    for a, b in zip(jax.tree.leaves(step(KEY, states, actions, params)),
                    jax.tree.leaves(step(KEY, states, actions, spikes)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_one_box_only_when_the_boxes_overlap():
    assert env.make_env_params().one_box
    assert not env.make_env_params(spike_gap=0.75).one_box  # touching boxes leave a slit
    assert not env.make_env_params(spike_gap=1.0, agent_side=0.75).one_box
    assert env.make_env_params(spike_gap=2.0, barrier_start=(4.5, 1.5), barrier_end=(4.5, 2.0)).one_box


@pytest.mark.parametrize("geometry", [
    {},  # the paper's vertical fence, 28 spikes
    {"barrier_start": (1.0, 9.0), "barrier_end": (8.7, 9.0), "spike_gap": 0.37},  # horizontal, gap not in binary
    {"barrier_start": (4.5, 14.0), "barrier_end": (4.5, 2.3), "spike_gap": 0.61},  # spaced downwards
])
def test_closed_form_tactile_distance_equals_the_distance_to_every_spike(geometry):
    """BT's closed form for a straight fence (env.tactile_distance) equals the minimum over the K spike
    centres (env.spike_distances) bit for bit, on positions all over and just around the fence."""
    params = env.make_env_params(**geometry)
    assert params.fence_axis == (0 if "barrier_start" in geometry and geometry["barrier_start"][1] ==
                                 geometry["barrier_end"][1] else 1)
    rng = np.random.default_rng(3)
    c = np.asarray(params.spike_centres)
    near = c[rng.integers(0, len(c), 20_000)] + rng.normal(scale=0.4, size=(20_000, 2))
    pos = np.concatenate([rng.uniform([-1, -1], [11, 16], size=(20_000, 2)), near]).astype(np.float32)
    closed = jax.jit(jax.vmap(lambda p: env.tactile_distance(p, params)))(pos)
    every = jax.jit(jax.vmap(lambda p: jnp.min(env.spike_distances(p, params))))(pos)
    np.testing.assert_array_equal(np.asarray(closed), np.asarray(every))
    general = dataclasses.replace(params, fence_axis=-1)
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(lambda p: env.tactile_distance(p, general)))(pos)),
                                  np.asarray(every))
