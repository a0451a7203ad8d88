"""Plain NumPy reference of one phase-2 step and of Algorithm 1 (SPEC §1-3, §5), float64.

Written for clarity, the way the paper's authors would write it: one seed at a time, a Python loop
over seeds, over the steps of an epoch and over the 55 joint actions, no JAX. It is the
correctness oracle of ``tests/test_reference.py`` and ``tests/test_em.py`` and the baseline of
``benchmarks/throughput.py``.
Everything here is read from ``SPEC.md`` (not from the engine), so that an agreement between the
two is evidence that both follow the specification:

* environment (§1): the agent's square moves by Step Forward then Step Aside, each through
  BarrierImpact (exact swept-box first contact with the spikes, tolerance 1e-9, the agent stops
  touching the spike) and MapBounds (a move that leaves the arena is skipped);
* observations and their discretisation (§1);
* the DDN with a hidden variable (§2): ``cpts[X][x', x, sf, sa, h]`` and ``hv[d, ha, bt, tvf]`` =
  ``P(HV=1 | x)``, the layout of ``acslwl_jax.model.ddn.DDN``; MEU by enumerating the 220 outcomes of
  each of the 55 actions with the HV marginalised;
* surprises (§3): ``C_S`` and ``s`` per observation variable, the utility distribution ``P_U``,
  ``C_U``, ``IP_HV``, p-values and the per-step test;
* hard weighted EM (§5, Algorithm 1): weighted counts with ``np.add.at``, a Python loop over
  iterations and seeds; and the same algorithm once more as a literal loop over transitions and
  cells (:func:`fit_hard`, :func:`m_step`, :func:`e_step`, ...; section "Algorithm 1, literally"),
  the independent cross-check of the vectorised :func:`em_fit_hard`.

A "model" is any object with attributes ``cpts`` (4 arrays) and ``hv`` (e.g. an
``acslwl_jax.model.ddn.DDN``); it is converted to float64 NumPy once by :func:`as_model`.
"""

from __future__ import annotations

import itertools
import math
import statistics
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

# ------------------------------------------------------------------------------------------
# Constants of SPEC §1-§3
# ------------------------------------------------------------------------------------------

CARDS = (5, 11, 2, 2)  # D, HA, BT, TVF
N_SF, N_SA = 5, 11
SF_EDGES = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5])
SA_EDGES = np.array([-2.5, -2.1, -1.6, -1.1, -0.7, -0.2, 0.2, 0.7, 1.1, 1.6, 2.1, 2.5])
HA_EDGES = -math.pi + 2.0 * math.pi * np.arange(12) / 11
CONTACT_TOL = 1e-9
P_FLOOR = 1e-12
V_FLOOR = 1e-12
NUMERATOR_TOL = 1e-9
EM_FLOOR = 1e-12


@dataclass(frozen=True)
class World:
    """The detour world of SPEC §1 (defaults: the paper's)."""

    width: float = 10.0
    height: float = 15.0
    target: tuple = (10.0, 7.5)
    start: tuple = (1.0, 7.5)
    orientation: float = 0.0
    agent_side: float = 0.75
    barrier: bool = True
    barrier_start: tuple = (4.5, 1.5)
    barrier_end: tuple = (4.5, 15.0)
    spike_gap: float = 0.5
    spike_length: float = 0.5
    tactile_range: float = 2.0
    visual_range: float = 2.0
    reach_radius: float = 0.5
    spikes: np.ndarray = field(init=False, repr=False)  # [K, 4] segments (x0, y0, x1, y1)
    centres: np.ndarray = field(init=False, repr=False)  # [K, 2]

    def __post_init__(self):
        b0, b1 = np.asarray(self.barrier_start, float), np.asarray(self.barrier_end, float)
        length = float(np.linalg.norm(b1 - b0))
        unit = (b1 - b0) / length
        k = int(math.floor(length / self.spike_gap + 1e-9)) + 1
        centres = np.array([b0 + i * self.spike_gap * unit for i in range(k)])
        normal = np.abs(np.array([-unit[1], unit[0]]))  # perpendicular to the barrier
        half = 0.5 * self.spike_length * normal
        object.__setattr__(self, "centres", centres)
        object.__setattr__(self, "spikes", np.concatenate([centres - half, centres + half], 1))


# ------------------------------------------------------------------------------------------
# Environment (SPEC §1)
# ------------------------------------------------------------------------------------------


def barrier_impact(pos, move, world: World):
    """Shorten ``pos -> pos + move`` to its first contact with a spike. Returns (new_pos, bumped).

    The agent's square (half-side r) overlaps a spike segment iff its centre lies in the open box
    ``[min(segment) - r, max(segment) + r]`` (the Minkowski sum). For each spike the move is
    inside the box (shrunk by the tolerance) for ``t`` in ``(t_enter, t_exit)``; the move is
    stopped at the smallest ``t_enter`` in ``[0, 1)``, with the entry coordinate on the box face.
    """
    pos = np.asarray(pos, float)
    move = np.asarray(move, float)
    if not world.barrier or (move[0] == 0 and move[1] == 0):
        return pos + move, False
    r = world.agent_side / 2
    first_t, first_box, first_axis = None, None, None
    for x0, y0, x1, y1 in world.spikes:
        lo = np.array([min(x0, x1) - r, min(y0, y1) - r])
        hi = np.array([max(x0, x1) + r, max(y0, y1) + r])
        t_enter, t_exit, enter_axis = -math.inf, math.inf, None
        for axis in (0, 1):
            a, b = lo[axis] + CONTACT_TOL, hi[axis] - CONTACT_TOL
            if move[axis] != 0:
                ta, tb = (a - pos[axis]) / move[axis], (b - pos[axis]) / move[axis]
                near, far = min(ta, tb), max(ta, tb)
                if near > t_enter:
                    t_enter, enter_axis = near, axis
                t_exit = min(t_exit, far)
            elif not (a < pos[axis] < b):  # never inside this slab
                t_enter, t_exit = math.inf, -math.inf
        if t_enter < t_exit and t_enter < 1 and t_exit > 0:
            t = max(t_enter, 0.0)
            if first_t is None or t < first_t:
                first_t, first_box, first_axis = t, (lo, hi), enter_axis
    if first_t is None:
        return pos + move, False
    new = pos + first_t * move
    lo, hi = first_box
    i = first_axis
    if i is not None:  # touch the face exactly (so that the agent can slide along the fence)
        new[i] = max(lo[i], pos[i]) if move[i] > 0 else min(hi[i], pos[i])
    return new, True


def map_bounds(pos, new_pos, world: World):
    """Skip a move whose end is outside the closed arena. Returns (position, skipped)."""
    inside = 0 <= new_pos[0] <= world.width and 0 <= new_pos[1] <= world.height
    return (np.asarray(new_pos, float), False) if inside else (np.asarray(pos, float), True)


def _unit(angle):
    """(cos, sin) of an angle, with the 6e-17 of cos(pi/2) rounded to 0."""
    u = np.array([math.cos(angle), math.sin(angle)])
    u[np.abs(u) < 1e-12] = 0.0
    return u


def env_step(pos, value, world: World):
    """Step Forward by ``value[0]`` then Step Aside by ``value[1]``. Returns (pos, bumped, reached).

    ``SF(s) = p + s (cos a, sin a)``, ``SA(s) = p + s (cos(a - pi/2), sin(a - pi/2))``.
    """
    a = world.orientation
    bumped = False
    for s, u in ((value[0], _unit(a)), (value[1], _unit(a - math.pi / 2))):
        moved, bump = barrier_impact(pos, s * u, world)
        pos, _ = map_bounds(pos, moved, world)
        bumped = bumped or bump
    reached = math.dist(pos, world.target) <= world.reach_radius
    return pos, bumped, reached


def observe(pos, world: World):
    """Continuous observations ``(D, HA, BT, TVF)`` of a position."""
    dx, dy = world.target[0] - pos[0], world.target[1] - pos[1]
    depth = math.hypot(dx, dy)
    heading = math.atan2(dy, dx) - world.orientation
    if heading > math.pi:
        heading -= 2 * math.pi
    elif heading < -math.pi:
        heading += 2 * math.pi
    cheb = min(max(abs(pos[0] - c[0]), abs(pos[1] - c[1])) for c in world.centres)
    tactile = int(world.barrier and cheb <= world.tactile_range)
    visual = int(depth <= world.visual_range and abs(heading) <= math.pi / 2)
    return depth, heading, tactile, visual


def discretize(obs, world: World):
    """Categories ``(D, HA, BT, TVF)``: D in 5 equal bins of [0, d_max], HA in 11 of [-pi, pi]."""
    depth, heading, tactile, visual = obs
    d_max = math.hypot(world.width, world.height)
    d_edges = d_max * (np.arange(6) / 5)
    d = int(np.searchsorted(d_edges[1:-1], depth, side="right"))
    ha = int(np.searchsorted(HA_EDGES[1:-1], heading, side="right"))
    return np.array([d, ha, tactile, visual])


def draw_action_value(rng, sf, sa):
    """The continuous ``(s_f, s_a)`` drawn uniformly inside the chosen categories."""
    return np.array([rng.uniform(SF_EDGES[sf], SF_EDGES[sf + 1]),
                     rng.uniform(SA_EDGES[sa], SA_EDGES[sa + 1])])


# ------------------------------------------------------------------------------------------
# DDN, utility and MEU (SPEC §2)
# ------------------------------------------------------------------------------------------


class Model(NamedTuple):
    """The DDN in the layout of ``acslwl_jax.model.ddn.DDN``, float64."""

    cpts: tuple  # 4 arrays [x', x, sf, sa, h]
    hv: np.ndarray  # [5, 11, 2, 2] P(HV=1 | x)


def as_model(model) -> Model:
    """A float64 NumPy copy of any object with ``cpts`` and ``hv``."""
    return Model(tuple(np.asarray(t, np.float64) for t in model.cpts),
                 np.asarray(model.hv, np.float64))


def base_utility(d, ha, bt, tvf):
    """``-2 D' - |HA' - 5| + 10 TVF'`` if ``BT' = 0`` else ``-10``."""
    return -10.0 if bt == 1 else -2.0 * d - abs(ha - 5) + 10.0 * tvf


def energy(sf, sa):
    """``E_SF(sf) + E_SA(sa) = 1 + 0.1 sqrt(sf) + 1 + 0.1 sqrt(|sa - 5|)``."""
    return 1 + 0.1 * math.sqrt(sf) + 1 + 0.1 * math.sqrt(abs(sa - 5))


BASE_UTILITY = np.zeros(CARDS)  # [5, 11, 2, 2]
for _x in np.ndindex(*CARDS):
    BASE_UTILITY[_x] = base_utility(*_x)
del _x


def utility(x_next, sf, sa):
    """Utility ``U(x', a)`` of an outcome after action (sf, sa)."""
    return BASE_UTILITY[tuple(x_next)] - energy(sf, sa)


def predictive_joint(model: Model, x, sf, sa):
    """``P(x' | x, a) = sum_h P(HV=h | x) prod_X T_X[x'_X, x_X, sf, sa, h]``, [5, 11, 2, 2]."""
    p1 = model.hv[tuple(x)]
    joint = np.zeros(CARDS)
    for h, w in ((0, 1.0 - p1), (1, p1)):
        d, ha, bt, tvf = (model.cpts[i][:, x[i], sf, sa, h] for i in range(4))
        joint += w * (d[:, None, None, None] * ha[None, :, None, None]
                      * bt[None, None, :, None] * tvf[None, None, None, :])
    return joint


def predictive_marginals(model: Model, x, sf, sa):
    """``P(X' | x, a)`` of each observation variable (the HV marginalised)."""
    p1 = model.hv[tuple(x)]
    return [(1.0 - p1) * model.cpts[i][:, x[i], sf, sa, 0] + p1 * model.cpts[i][:, x[i], sf, sa, 1]
            for i in range(4)]


def expected_utility(model: Model, x):
    """``EU[sf, sa] = sum_{x'} P(x' | x, a) U(x', a)`` for the 55 actions, [5, 11]."""
    eu = np.zeros((N_SF, N_SA))
    for sf in range(N_SF):
        for sa in range(N_SA):
            u = BASE_UTILITY - energy(sf, sa)  # U(x', a) of the 220 outcomes
            eu[sf, sa] = np.sum(predictive_joint(model, x, sf, sa) * u)
    return eu


def select_action(model: Model, x):
    """MEU action ``argmax EU`` (ties: the first in the order sf * 11 + sa): (sf, sa, meu)."""
    eu = expected_utility(model, x)
    best = int(np.argmax(eu.reshape(-1)))
    return best // N_SA, best % N_SA, float(eu.reshape(-1)[best])


# ------------------------------------------------------------------------------------------
# Planning horizon (SPEC §5 "Planning horizon"): value iteration on the materialised transition
# ------------------------------------------------------------------------------------------

STATES = list(np.ndindex(*CARDS))  # the 220 observation states, flat index = C order of (d, ha, bt, tvf)


def transition_tensor(model: Model):
    """``P[x, a, x'] = P(x' | x, a)``, the HV-marginalised transition of SPEC §2, float64[220, 55, 220].

    Materialised state by state and action by action from :func:`predictive_joint` (the oracle the
    engine's factorised contraction must agree with; the engine never builds it).
    """
    model = as_model(model)
    p = np.zeros((len(STATES), N_SF * N_SA, len(STATES)))
    for i, x in enumerate(STATES):
        for sf in range(N_SF):
            for sa in range(N_SA):
                p[i, sf * N_SA + sa] = predictive_joint(model, x, sf, sa).reshape(-1)
    return p


def reward_table():
    """``U[a, x'] = U(x', a)``, float64[55, 220] (paper utility)."""
    return np.array([[utility(xn, sf, sa) for xn in STATES] for sf in range(N_SF) for sa in range(N_SA)])


def value_iteration(model, horizon: int, gamma: float = 0.9):
    """H finite-horizon backups over the 220 states (SPEC §5), on the materialised transition.

    ``Q_k(x, a) = sum_{x'} P(x'|x, a) [U(x', a) + gamma V_{k-1}(x')]``, ``V_k = max_a Q_k``, ``V_0 = 0``.

    Returns:
      ``(q, eu, action)``: ``Q_H`` and ``EU_1 = Q_1`` as float64[220, 55], and the chosen flat action
      ``argmax_a Q_H`` (ties: the lowest flat index) as int[220].
    """
    p = transition_tensor(model)
    u = reward_table()
    eu = np.einsum("iaj,aj->ia", p, u)
    v = np.zeros(len(STATES))
    q = eu
    for _ in range(horizon):
        q = eu + gamma * np.einsum("iaj,j->ia", p, v)
        v = q.max(axis=1)
    return q, eu, np.argmax(q, axis=1)


# ------------------------------------------------------------------------------------------
# Surprise (SPEC §3)
# ------------------------------------------------------------------------------------------


def entropy(p):
    """``H(P) = -sum p log p`` with logs of ``clip(p, 1e-12, 1)``."""
    return float(-np.sum(p * np.log(np.clip(p, P_FLOOR, 1.0))))


def information_dispersion(p):
    """``V_I(P) = sum p (log p)^2 - H(P)^2``."""
    log_p = np.log(np.clip(p, P_FLOOR, 1.0))
    return float(np.sum(p * log_p**2) - entropy(p) ** 2)


def signed_information(p, i):
    """``s_i = (-log p_i - H(P)) / sqrt(V_I(P))``; 0 when the numerator is below 1e-9."""
    num = -math.log(min(max(float(p[i]), P_FLOOR), 1.0)) - entropy(p)
    if abs(num) < NUMERATOR_TOL:
        return 0.0
    return num / math.sqrt(max(information_dispersion(p), V_FLOOR))


def surprise_coefficient(p, i):
    """``C_S(x_i || P) = |-log p_i - H(P)| / sqrt(V_I(P))``."""
    return abs(signed_information(p, i))


def utility_distribution(joint):
    """``P_U``: the predictive joint grouped by utility value. Returns (values, probabilities)."""
    values = np.unique(BASE_UTILITY)
    probs = np.array([joint[BASE_UTILITY == v].sum() for v in values])
    return values, probs


def influence_probability(c_u):
    """``IP_HV = P(HV=1 | C_U)`` with ``P(HV=0 | C_U) = 1/2 -+ 1/2 F(|C_U|)``, F = chi_1 CDF."""
    f = math.erf(abs(c_u) / math.sqrt(2.0))
    p_hv0 = 0.5 - 0.5 * f if c_u < 0 else 0.5 + 0.5 * f
    return 1.0 - p_hv0


def step_surprises(model: Model, x, sf, sa, x_next, meu, alpha=0.05, detect_threshold=None):
    """Surprise statistics of one observed transition (SPEC §3, §4). Returns a dict."""
    z = statistics.NormalDist().inv_cdf(1 - alpha / 2)
    threshold = 1 - alpha / 2 if detect_threshold is None else detect_threshold
    marginals = predictive_marginals(model, x, sf, sa)
    s = np.array([signed_information(m, x_next[i]) for i, m in enumerate(marginals)])
    c_s = np.abs(s)
    values, p_u = utility_distribution(predictive_joint(model, x, sf, sa))
    u = utility(x_next, sf, sa)
    i_u = int(np.searchsorted(values, BASE_UTILITY[tuple(x_next)]))
    c_u = surprise_coefficient(p_u, i_u) * (1.0 if u >= meu else -1.0)
    ip = influence_probability(c_u)
    p_value = np.array([math.erfc(c / math.sqrt(2.0)) for c in c_s])  # 2 (1 - Phi(C_S))
    return dict(utility=u, c_u=c_u, ip_hv=ip, c_s=c_s, s=s, p_value=p_value,
                reject=c_s >= z, latent=(c_u < 0) and (ip >= threshold))


# ------------------------------------------------------------------------------------------
# One epoch of one seed, and a batch of seeds (SPEC §6.2)
# ------------------------------------------------------------------------------------------


def rollout(model, world: World, t_max: int, rng, alpha=0.05):
    """One epoch of MEU interaction; stops when the target is reached. Returns a list of dicts."""
    model = as_model(model)
    pos = np.asarray(world.start, float)
    x = discretize(observe(pos, world), world)
    steps = []
    for _ in range(t_max):
        sf, sa, meu = select_action(model, x)
        value = draw_action_value(rng, sf, sa)
        new_pos, bumped, reached = env_step(pos, value, world)
        x_next = discretize(observe(new_pos, world), world)
        stats = step_surprises(model, x, sf, sa, x_next, meu, alpha)
        steps.append(dict(pos=pos, pos_next=new_pos, x=x, x_next=x_next, action=(sf, sa),
                          value=value, bumped=bumped, meu=meu, reached=reached, **stats))
        pos, x = new_pos, x_next
        if reached:
            break
    return steps


def run_seeds(models, n_seeds: int, t_max: int, seed: int = 0, world: World | None = None):
    """Roll out ``n_seeds`` seeds one after the other (``models``: one model, or a list of them)."""
    world = World() if world is None else world
    out = []
    for i in range(n_seeds):
        model = models[i] if isinstance(models, list) else models
        out.append(rollout(model, world, t_max, np.random.default_rng([seed, i])))
    return out


# ------------------------------------------------------------------------------------------
# Algorithm 1: hard weighted EM (SPEC §5)
# ------------------------------------------------------------------------------------------


def em_weights(utility, valid, first):
    """``w_0 = 1``, ``w_i = 1 + |U_{i-1} - U_i|``: 1 after an epoch start or an invalid step, 0 if
    invalid."""
    u = np.asarray(utility, float)
    w = np.ones(len(u))
    w[1:] = 1.0 + np.abs(u[:-1] - u[1:])
    restart = np.asarray(first, bool).copy()
    restart[0] = True
    restart[1:] |= ~np.asarray(valid, bool)[:-1]
    w[restart] = 1.0
    w[~np.asarray(valid, bool)] = 0.0
    return w


def em_m_step(prior0, x, xn, a, w, z, parents, children, kappa, update_hv0=False):
    """Weighted counts and MAP blend. ``prior0``: the 4 CPTs before the HV ([x', x, sf, sa]).

    ``P(HV=1 | pa) = (n1 + kappa/2) / (n + kappa)`` over the masked parents (0.5 without data);
    child columns ``(n + kappa T0) / (sum n + kappa)`` (T0 without data); the h = 0 slice stays
    T0 unless ``update_hv0``; non-children keep T0 in both slices. Returns (hv, cpts).
    """
    idx = (x[:, 0], x[:, 1], x[:, 2], x[:, 3])
    total, ones = np.zeros(CARDS), np.zeros(CARDS)
    np.add.at(total, idx, w)
    np.add.at(ones, idx, w * z)
    for k in range(4):  # pool the counts over the non-parent axes
        if not parents[k]:
            total = np.broadcast_to(total.sum(axis=k, keepdims=True), CARDS)
            ones = np.broadcast_to(ones.sum(axis=k, keepdims=True), CARDS)
    with np.errstate(invalid="ignore", divide="ignore"):
        hv = np.where(total > 0, (ones + 0.5 * kappa) / (total + kappa), 0.5)
    cpts = []
    for c in range(4):
        t0 = prior0[c][..., None]  # [K, K, 5, 11, 1]
        table = np.concatenate([t0, t0], axis=-1)
        if children[c]:
            counts = np.zeros(table.shape)
            np.add.at(counts, (xn[:, c], x[:, c], a[:, 0], a[:, 1], z), w)
            col = counts.sum(axis=0, keepdims=True)
            with np.errstate(invalid="ignore", divide="ignore"):
                learned = np.where(col > 0, (counts + kappa * t0) / (col + kappa), t0)
            table[..., 1] = learned[..., 1]
            if update_hv0:
                table[..., 0] = learned[..., 0]
        cpts.append(table)
    return hv, cpts


def em_scores(hv, cpts, children, x, xn, a):
    """``s[i, h] = log P(h | x_i) + sum_{c child} log T_c[x'_{i,c}, x_{i,c}, a_i, h]``, [N, 2]."""
    p1 = hv[x[:, 0], x[:, 1], x[:, 2], x[:, 3]]
    s = np.log(np.maximum(np.stack([1.0 - p1, p1], axis=1), EM_FLOOR))
    for c in range(4):
        if children[c]:
            s += np.log(np.maximum(cpts[c][xn[:, c], x[:, c], a[:, 0], a[:, 1], :], EM_FLOOR))
    return s


def em_fit_hard(prior0, x, xn, a, ip_hv, utility, valid, first, parents, children, kappa=1.0,
                tol=1e-6, max_iters=100, update_hv0=False):
    """Algorithm 1 for one seed. Returns a dict (hv, cpts, iterations, max_change, loglik)."""
    x, xn, a = (np.asarray(v, np.int64) for v in (x, xn, a))
    valid = np.asarray(valid, bool)
    w = em_weights(utility, valid, first)
    z = ((np.asarray(ip_hv) > 0.5) & valid).astype(np.int64)  # E-step 0
    hv, cpts = em_m_step(prior0, x, xn, a, w, z, parents, children, kappa, update_hv0)
    it, change = 0, math.inf
    while it < max_iters:
        s = em_scores(hv, cpts, children, x, xn, a)  # E-step under the previous parameters
        z = ((s[:, 1] > s[:, 0]) & valid).astype(np.int64)
        hv_new, cpts_new = em_m_step(prior0, x, xn, a, w, z, parents, children, kappa, update_hv0)
        change = max([np.abs(hv_new - hv).max()]
                     + [np.abs(p - q).max() for p, q in zip(cpts_new, cpts, strict=True)])
        hv, cpts, it = hv_new, cpts_new, it + 1
        if change <= tol:
            break
    s = em_scores(hv, cpts, children, x, xn, a)
    loglik = float(np.sum(w * s[np.arange(len(z)), z]))
    return dict(hv=hv, cpts=cpts, iterations=it, max_change=change, loglik=loglik)


def em_fit_seeds(prior0, data, parents, children, kappa=1.0, tol=1e-6, max_iters=100,
                 update_hv0=False):
    """Algorithm 1 for every seed of a batch, one after the other.

    ``data``: a mapping (or NamedTuple such as ``acslwl_jax.model.em.Transitions``) of arrays with a
    leading seed axis: x, x_next, action, ip_hv, utility, valid, first.
    """
    get = (lambda k: data[k]) if isinstance(data, dict) else (lambda k: getattr(data, k))
    cols = {k: np.asarray(get(k)) for k in ("x", "x_next", "action", "ip_hv", "utility", "valid",
                                            "first")}
    return [em_fit_hard(prior0, cols["x"][i], cols["x_next"][i], cols["action"][i],
                        cols["ip_hv"][i], cols["utility"][i], cols["valid"][i], cols["first"][i],
                        parents, children, kappa, tol, max_iters, update_hv0)
            for i in range(cols["x"].shape[0])]


# ----------------------------------------------------------------------------------------------
# Algorithm 1, literally (pure-Python loops over transitions and cells)
#
# Plain NumPy / Python-loop reference of Algorithm 1 (hard weighted EM), SPEC §5.
#
# Written independently of ``acslwl_jax.model.em`` (no JAX, explicit loops over transitions and cells) so
# that the tests can compare the vectorised engine with a literal reading of the specification:
#
# * ``w_0 = 1``, ``w_i = 1 + |U_{i-1} - U_i|``; 1 at the first transition of an epoch (or after an
#   invalid one); 0 where invalid;
# * E-step 0: ``HV_i = 1[IP_HV_i > 0.5]``;
# * M-step: ``P(HV=1 | pa) = (n1 + kappa/2) / (n + kappa)`` over the joint of the masked parents,
#   0.5 where ``n = 0``; child columns ``(n + kappa T0) / (sum n + kappa)``, T0 where ``sum n = 0``;
#   the h=0 slice of a child stays T0 unless ``update_hv0``; non-children keep T0 in both slices;
# * E-step t: ``argmax_h log P(h | pa_i) + sum_children log T_c[..., h]`` (floor 1e-12, ties -> 0);
# * stop when the largest absolute parameter change is <= tol or after ``max_iters`` iterations.
#
# Everything is float64.


def weights(utility, valid, first):
    n = len(utility)
    w = np.zeros(n)
    for i in range(n):
        if not valid[i]:
            continue
        if i == 0 or first[i] or not valid[i - 1]:
            w[i] = 1.0
        else:
            w[i] = 1.0 + abs(float(utility[i - 1]) - float(utility[i]))
    return w


def initial_threshold(ip_hv, valid):
    return np.array([1 if (valid[i] and ip_hv[i] > 0.5) else 0 for i in range(len(ip_hv))])


def m_step(prior_cpts, x, xn, a, w, z, parents, children, kappa, update_hv0=False):
    """Returns (hv [5,11,2,2], cpts list of [K,K,5,11,2]); prior_cpts: the h=0 tables [K,K,5,11]."""
    masked = [k for k in range(4) if parents[k]]
    n_tot, n_one = {}, {}
    for i in range(len(w)):
        if w[i] == 0:
            continue
        key = tuple(int(x[i, k]) for k in masked)
        n_tot[key] = n_tot.get(key, 0.0) + w[i]
        n_one[key] = n_one.get(key, 0.0) + w[i] * z[i]
    hv = np.zeros(CARDS)
    for cell in itertools.product(*(range(c) for c in CARDS)):
        key = tuple(cell[k] for k in masked)
        tot = n_tot.get(key, 0.0)
        hv[cell] = (n_one[key] + 0.5 * kappa) / (tot + kappa) if tot > 0 else 0.5

    cpts = []
    for c in range(4):
        k = CARDS[c]
        p0 = np.asarray(prior_cpts[c], dtype=np.float64)
        t = np.stack([p0, p0], axis=-1)
        if children[c]:
            counts = np.zeros((k, k, 5, 11, 2))
            for i in range(len(w)):
                if w[i] == 0:
                    continue
                counts[xn[i, c], x[i, c], a[i, 0], a[i, 1], z[i]] += w[i]
            for xp in range(k):
                for sf in range(5):
                    for sa in range(11):
                        for h in (0, 1):
                            if h == 0 and not update_hv0:
                                continue
                            col = counts[:, xp, sf, sa, h]
                            s = col.sum()
                            if s > 0:
                                blend = (col + kappa * p0[:, xp, sf, sa]) / (s + kappa)
                                t[:, xp, sf, sa, h] = blend
        cpts.append(t)
    return hv, cpts


def _score(hv, cpts, children, xi, xni, ai, h):
    p = hv[tuple(xi)]
    s = math.log(max(p if h == 1 else 1.0 - p, EM_FLOOR))
    for c in range(4):
        if children[c]:
            s += math.log(max(cpts[c][xni[c], xi[c], ai[0], ai[1], h], EM_FLOOR))
    return s


def e_step(hv, cpts, children, x, xn, a, valid):
    z = np.zeros(len(x), dtype=np.int64)
    for i in range(len(x)):
        if valid[i]:
            s0 = _score(hv, cpts, children, x[i], xn[i], a[i], 0)
            s1 = _score(hv, cpts, children, x[i], xn[i], a[i], 1)
            z[i] = 1 if s1 > s0 else 0
    return z


def complete_loglik(hv, cpts, children, x, xn, a, w, z):
    return sum(w[i] * _score(hv, cpts, children, x[i], xn[i], a[i], z[i])
               for i in range(len(w)) if w[i] != 0)


def marginal_loglik(hv, cpts, children, x, xn, a, w):
    total = 0.0
    for i in range(len(w)):
        if w[i] != 0:
            s = [_score(hv, cpts, children, x[i], xn[i], a[i], h) for h in (0, 1)]
            m = max(s)
            total += w[i] * (m + math.log(sum(math.exp(v - m) for v in s)))
    return total


def max_change(hv_a, cpts_a, hv_b, cpts_b):
    diffs = [np.abs(p - q).max() for p, q in zip(cpts_a, cpts_b, strict=True)]
    return max([np.abs(hv_a - hv_b).max()] + diffs)


def fit_hard(prior_cpts, x, xn, a, ip_hv, utility, valid, first, parents, children, kappa, tol,
             max_iters=100, update_hv0=False):
    """Algorithm 1. Returns a dict with per-iteration assignments / models / logliks."""
    x, xn, a = (np.asarray(v, dtype=np.int64) for v in (x, xn, a))
    w = weights(utility, valid, first)
    z = initial_threshold(ip_hv, valid)
    hv, cpts = m_step(prior_cpts, x, xn, a, w, z, parents, children, kappa, update_hv0)
    out = {"weights": w, "assignments": [z], "hv": [hv], "cpts": [cpts],
           "loglik": [complete_loglik(hv, cpts, children, x, xn, a, w, z)]}
    it, change = 0, math.inf
    while it < max_iters:
        z = e_step(hv, cpts, children, x, xn, a, valid)
        hv_new, cpts_new = m_step(prior_cpts, x, xn, a, w, z, parents, children, kappa,
                                  update_hv0)
        change = max_change(hv_new, cpts_new, hv, cpts)
        hv, cpts = hv_new, cpts_new
        it += 1
        out["assignments"].append(z)
        out["hv"].append(hv)
        out["cpts"].append(cpts)
        out["loglik"].append(complete_loglik(hv, cpts, children, x, xn, a, w, z))
        if change <= tol:
            break
    out["iterations"] = it
    out["max_change"] = change
    out["marginal_loglik"] = marginal_loglik(hv, cpts, children, x, xn, a, w)
    return out
