"""The agent's dynamic decision network (DDN): CPT tensors, hidden-variable masks, prediction, MEU.

SPEC §2 (paper §3.4 and the appendix "Transition Probabilities"). Chance variables at t and t+1 are
X in (D, HA, BT, TVF) with 5, 11, 2, 2 categories; the decisions are SF (5) and SA (11), 55 joint
actions. Each X_{t+1} has parents X_t, SF_t, SA_t and, when X is a child of the hidden variable,
HV_t. Structure is data: the binary HV is always present in the tensors::

    cpts[X][x', x, sf, sa, h] = P(X_{t+1} = x' | X_t = x, SF = sf, SA = sa, HV_t = h)
    hv[d, ha, bt, tvf]        = P(HV_t = 1 | pa(HV)_t)   (constant along non-parent axes)

so that the predictive distribution of the next observation x' = (D', HA', BT', TVF') is the
mixture of two products (SPEC §2 "MEU")::

    P(x' | x_t, a) = sum_h P(HV = h | x_t) prod_X cpts[X][x'_X, x_{t,X}, a, h].

"No HV" is ``hv == 0`` (then the mixture is the h = 0 product exactly); a non-child X has equal h
slices.

**An HV of cardinality K > 2** (``em.hv_card``, issue 24, beyond the paper): the last CPT axis has K
entries and ``hv`` gains a last axis of K - 1, ``hv[..., k - 1] = P(HV_t = k | pa(HV)_t)`` for
k = 1..K-1 (``P(HV = 0) = 1 - sum``); the mixture runs over the K values (:func:`mix`). Every
function below reads K from the tables' shapes; with K = 2 the layout and every operation are the
binary ones above, so the default engine computes the same bits.

Every function below is pure, jit-able and vmap-able over models (stacked ``DDN`` pytrees) and over
states; ``paper_prior`` and ``check_ddn`` are host-side (NumPy) by design.

Expected utility and MEU (paper §5.1.1, eq:MEU)::

    EU(a)  = E_{P(x' | x_t, a)} [U(x', a)],     a* = argmax_a EU(a),     MEU(t) = EU(a*),

computed exactly and factorised (see ``expected_utility``), never by sampling.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from acslwl_jax.model import utility as _u
from acslwl_jax.vocab import (  # noqa: F401  (re-exported: ddn.OBS_NAMES etc.)
    N_ACTIONS,
    N_BT,
    N_D,
    N_HA,
    N_HV,
    N_SA,
    N_SF,
    N_TVF,
    OBS_CARDS,
    OBS_NAMES,
)

Array = jax.Array

# Cardinalities (SPEC §2). Observation variables are ordered (D, HA, BT, TVF) everywhere.
CPT_SHAPES = tuple((n, n, N_SF, N_SA, N_HV) for n in OBS_CARDS)
# (5,5,5,11,2), (11,11,5,11,2), (2,2,5,11,2), (2,2,5,11,2)
HV_SHAPE = OBS_CARDS  # (5, 11, 2, 2)


class DDN(NamedTuple):
    """The agent's DDN as a pytree of arrays (SPEC §2; shapes without a batch axis).

    Attributes:
      cpts: 4 arrays in the order (D, HA, BT, TVF); ``cpts[X][x_next, x_prev, sf, sa, h]``, shapes
        (5,5,5,11,2), (11,11,5,11,2), (2,2,5,11,2), (2,2,5,11,2). Column-stochastic: the sum over
        axis 0 is 1 for every (x_prev, sf, sa, h).
      hv: float[5, 11, 2, 2], ``P(HV_t = 1 | D_t, HA_t, BT_t, TVF_t)`` over the full joint of x_t
        (a table depending only on the masked parents is constant along the other axes).
        All zeros means "no hidden variable".
      parents: bool[4], HV parent mask over (D, HA, BT, TVF) at time t.
      children: bool[4], HV child mask over (D, HA, BT, TVF) at time t+1; for a non-child X,
        ``cpts[X][..., 1] == cpts[X][..., 0]``.
    """

    cpts: tuple  # (Array[5,5,5,11,2], Array[11,11,5,11,2], Array[2,2,5,11,2], Array[2,2,5,11,2])
    hv: Array  # float[5, 11, 2, 2]
    parents: Array  # bool[4]
    children: Array  # bool[4]


# --------------------------------------------------------------------------------------------
# Paper prior (host side)
# --------------------------------------------------------------------------------------------

# The appendix HA matrix exactly as printed (row = HA_{t+1}, column = HA_t). "m"/"p" = the -/+
# superscripts. Reproduced verbatim so that it can be compared with the paper by eye.
_HA_PRINTED = """
F1  F1m 0   0   0   0   0   0   0   0   F4p
F1p F1  F1m 0   0   0   0   0   0   0   0
0   F1p F1  F2m 0   0   0   0   0   0   0
0   0   F1p F1  F2m 0   0   0   0   0   0
0   0   0   F2p F1  F2m 0   0   0   0   0
0   0   0   0   F2p F1  F3m 0   0   0   0
0   0   0   0   0   F2p F1  F3m 0   0   0
0   0   0   0   0   0   F3p F1  F4m 0   0
0   0   0   0   0   0   0   F3p F1  F4m 0
0   0   0   0   0   0   0   0   F4p F1  F4m
F1m 0   0   0   0   0   0   0   0   F4p F1
"""
_HA_LAYOUT = tuple(tuple(line.split()) for line in _HA_PRINTED.strip().splitlines())


def _ha_functions(p: float) -> dict:
    """The appendix's F functions of (SF, SA) as float64 arrays [5, 11] (SF, SA = categories)."""
    sf = np.arange(N_SF, dtype=np.float64)[:, None]
    sa = np.arange(N_SA, dtype=np.float64)[None, :]
    s = (sa - 5.0) / 5.0
    pos = np.maximum(0.0, s) + 0.0 * sf  # broadcast to (5, 11)
    neg = -np.minimum(0.0, s) + 0.0 * sf
    fwd = (1.0 - p) * sf / 6.0 + 0.0 * sa
    return {
        "F1": p * (1.0 - np.abs(s)) + (1.0 - p) * (1.0 - sf / 6.0),
        "F1m": p * pos + fwd,
        "F1p": p * neg,
        "F2m": p * neg + fwd,
        "F2p": p * pos,
        "F3m": p * neg,
        "F3p": p * pos + fwd,
        "F4m": p * pos,
        "F4p": p * neg + fwd,
        "0": np.zeros((N_SF, N_SA)),
    }


@dataclasses.dataclass(frozen=True)
class PriorConstants:
    """The constants of the appendix prior (SPEC §2); the defaults are the paper's values.

    Attributes (config keys ``agent.*``):
      p: HA balance between SA and SF in the F functions (0.2).
      l_left, l_straight, l_right: ``L = P(BT'=0 | BT=1)`` for SA < 5, SA = 5, SA > 5
        (0.5, 0.6, 0.65).
      c_straight, c_aside: ``C = P(BT'=0 | BT=0)`` for SA = 5 and SA != 5 (0.99, 0.95).
      d_up: probability that D increases by one bin, ``P(D'=j+1 | D=j)`` for j = 0..3 (0: the
        appendix gives D increases probability 0). Taken from the "stay" mass: for 1 <= j <= 3,
        ``P(D'=j | D=j) = 1 - SF/6 - d_up``; from D = 0, ``P(D'=1) = 0.0001 + 0.9999 d_up``. In
        [0, 1/3] so that every column stays a distribution (SF/6 <= 2/3).
      zero_mass: a, prior smoothing (SPEC §5, "Beyond the paper"): a is added to every cell of a D
        or HA column that is exactly 0, and the column is divided by its new sum (1 + a n_0 with
        n_0 zero cells), so outcomes the appendix calls impossible become improbable. 0 (the
        default) leaves the tables untouched (bit for bit). In [0, 1].
    """

    p: float = 0.2
    l_left: float = 0.5
    l_straight: float = 0.6
    l_right: float = 0.65
    c_straight: float = 0.99
    c_aside: float = 0.95
    d_up: float = 0.0
    zero_mass: float = 0.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            name = "agent." + f.name
            try:
                v = float(getattr(self, f.name))
            except (TypeError, jax.errors.ConcretizationTypeError) as e:
                raise TypeError(
                    f"{name} must be a concrete number (paper_prior is host-side), got {getattr(self, f.name)!r}"
                ) from e
            hi = 1.0 / 3.0 if f.name == "d_up" else 1.0
            if not (np.isfinite(v) and 0.0 <= v <= hi):
                raise ValueError(f"{name} must lie in [0, {'1/3' if f.name == 'd_up' else 1}], got {v}")
            object.__setattr__(self, f.name, v)


PAPER_PRIOR = PriorConstants()  # the appendix's values


def _paper_prior_np(p: float | PriorConstants) -> tuple:
    """The four appendix CPTs as float64 arrays ``T[x_next, x_prev, sf, sa]`` (no HV axis)."""
    k = p if isinstance(p, PriorConstants) else PriorConstants(p=p)
    sf = np.arange(N_SF, dtype=np.float64)[:, None] + np.zeros((1, N_SA))  # (5, 11)
    sa = np.arange(N_SA, dtype=np.float64)[None, :] + np.zeros((N_SF, 1))  # (5, 11)

    # D: from D = j >= 1 one bin closer with prob SF/6, else stay (or, with d_up, one bin farther);
    # D = 0 is (almost) absorbing.
    t_d = np.zeros((N_D, N_D, N_SF, N_SA))
    t_d[0, 0] = 0.9999 * (1.0 - k.d_up)
    t_d[1, 0] = 0.0001 + 0.9999 * k.d_up
    for j in range(1, N_D):
        up = k.d_up if j < N_D - 1 else 0.0
        t_d[j - 1, j] = sf / 6.0
        t_d[j, j] = 1.0 - sf / 6.0 - up if up else 1.0 - sf / 6.0
        if j < N_D - 1:
            t_d[j + 1, j] = up

    # HA: the printed matrix, entry by entry.
    f = _ha_functions(k.p)
    t_ha = np.stack([np.stack([f[name] for name in row]) for row in _HA_LAYOUT])  # (11, 11, 5, 11)
    if k.zero_mass > 0.0:
        t_d, t_ha = smooth_zero_cells(t_d, k.zero_mass), smooth_zero_cells(t_ha, k.zero_mass)

    # BT: C = P(BT'=0 | BT=0), L = P(BT'=0 | BT=1).
    c = np.where(sa == 5, k.c_straight, k.c_aside)
    l_ = np.where(sa < 5, k.l_left, np.where(sa == 5, k.l_straight, k.l_right))
    t_bt = np.stack([np.stack([c, l_]), np.stack([1.0 - c, 1.0 - l_])])  # (2, 2, 5, 11)

    # TVF: r = |SA - 5| / 5.
    r = np.abs(sa - 5.0) / 5.0
    t_tvf = np.stack(
        [
            np.stack([np.full_like(r, 0.9), 0.4 * r + 0.01 * (1.0 - r)]),
            np.stack([np.full_like(r, 0.1), 0.6 * r + 0.99 * (1.0 - r)]),
        ]
    )  # (2, 2, 5, 11)
    return t_d, t_ha, t_bt, t_tvf


def smooth_zero_cells(table: np.ndarray, mass: float) -> np.ndarray:
    """Prior smoothing (``agent.zero_mass``, SPEC §5): ``mass`` added to every cell that is exactly 0,
    each column (axis 0, the value at t+1) renormalised. float64[K, K, ...] -> the same shape."""
    t = np.asarray(table, np.float64)
    t = t + mass * (t == 0.0)
    return t / t.sum(axis=0, keepdims=True)


def _validate_tables_np(cpts, hv, atol: float, where: str) -> None:
    """Host-side checks of CPT / HV tables (trailing shapes; any leading batch axes; an HV of any
    cardinality K in :data:`HV_CARDS`, read from ``cpts[D]``'s last axis)."""
    batch = None
    k = int(np.shape(cpts[0])[-1]) if np.ndim(cpts[0]) else N_HV
    k = k if k in HV_CARDS + (TWO_HV_CARD,) else N_HV  # an unknown K fails the shape check below
    for name, t, shape in zip(OBS_NAMES, cpts, CPT_SHAPES, strict=True):
        shape = shape[:-1] + (k,)
        label = f"{where} table cpts[{name}] (T_{name}[x_next, x_prev, sf, sa, h])"
        t = np.asarray(t, dtype=np.float64)
        if t.ndim < 5 or t.shape[-5:] != shape:
            want = ", ".join(map(str, shape))
            raise ValueError(f"{label}: shape {t.shape}, expected (..., {want})")
        if batch is None:
            batch = t.shape[:-5]
        elif t.shape[:-5] != batch:
            raise ValueError(f"{label}: batch shape {t.shape[:-5]} differs from cpts[D]'s {batch}")
        if not np.all(np.isfinite(t)):
            raise ValueError(f"{label}: contains NaN or inf")
        lo, hi = float(t.min()), float(t.max())
        if lo < -atol or hi > 1.0 + atol:
            raise ValueError(
                f"{label}: entries must lie in [0, 1], found range [{lo:.3g}, {hi:.3g}]"
            )
        sums = t.sum(axis=-5)  # (..., x_prev, sf, sa, h)
        err = np.abs(sums - 1.0)
        if err.max() > atol:
            idx = np.unravel_index(int(np.argmax(err)), err.shape)
            *b, x_prev, sf, sa, h = (int(i) for i in idx)
            at = f"batch {tuple(b)}, " if b else ""
            raise ValueError(
                f"{label}: column ({at}x_prev={x_prev}, sf={sf}, sa={sa}, h={h}) sums to "
                f"{sums[idx]:.8g}, not 1 (atol {atol:g}); CPTs are column-stochastic over axis 0"
            )
    if hv is not None:
        label = f"{where} table hv (P(HV=1 | D, HA, BT, TVF))"
        hv = np.asarray(hv, dtype=np.float64)
        want = batch + HV_SHAPE + (() if k == N_HV else (k - 1,))
        if hv.shape != want:
            raise ValueError(f"{label}: shape {hv.shape}, expected {want}")
        if not np.all(np.isfinite(hv)):
            raise ValueError(f"{label}: contains NaN or inf")
        if hv.size and (hv.min() < -atol or hv.max() > 1.0 + atol):
            raise ValueError(
                f"{label}: entries must lie in [0, 1], found range [{hv.min():.3g}, {hv.max():.3g}]"
            )
        if k > N_HV and hv.size and hv.sum(axis=-1).max() > 1.0 + atol:
            raise ValueError(f"{label}: P(HV=1..{k - 1} | x) sums to more than 1 "
                             f"({hv.sum(axis=-1).max():.8g}) at some x")


def paper_prior(p: float | PriorConstants = 0.2, dtype=None, hv_card: int = N_HV) -> DDN:
    """The initial DDN of the paper (SPEC §2, paper appendix "Transition Probabilities").

    Built from the appendix formulas, column = value at t, row = value at t+1, SF and SA the
    category indices (q = SF/6, s = (SA-5)/5, r = |SA-5|/5):

    - D: ``P(D'=j-1 | D=j) = q``, ``P(D'=j | D=j) = 1 - q`` for j >= 1; from D=0: stay 0.9999,
      to 1 0.0001.
    - HA: the printed 11 x 11 matrix (wrapping: row 10 of column 0 is F1-, row 0 of column 10
      is F4+)::

        F1  = p (1 - |s|) + (1-p)(1 - q)
        F1- = p max(0,s) + (1-p) q      F1+ = p max(0,-s)
        F2- = p max(0,-s) + (1-p) q     F2+ = p max(0,s)
        F3- = p max(0,-s)               F3+ = p max(0,s) + (1-p) q
        F4- = p max(0,s)                F4+ = p max(0,-s) + (1-p) q

      Every column is F1 plus one F-/F+ pair of one index, so it sums to 1 for every (sf, sa).
    - TVF: from 0: [0.9, 0.1]; from 1: [0.4 r + 0.01 (1-r), 0.6 r + 0.99 (1-r)].
    - BT: from 0: [C, 1-C], C = 0.99 if SA = 5 else 0.95; from 1: [L, 1-L], L = 0.5 (SA<5),
      0.6 (SA=5), 0.65 (SA>5).

    Every constant is a field of :class:`PriorConstants` (the prior family of issue #15; config
    ``agent.*``); with the defaults the tables are the appendix's exactly (bit for bit).

    The HV slice h=1 is a copy of h=0, ``hv`` is all zeros and both masks are False (no HV).
    The tables are validated host-side (float64) before returning: every column sums to 1 within
    1e-6 and every entry lies in [0, 1].

    Args:
      p: the HA balance between SA and SF (config ``agent.p``), a concrete number in [0, 1], or a
        :class:`PriorConstants` holding every constant of the prior.
      dtype: float dtype of the tables (default: JAX's default float, float32 unless x64).
      hv_card: K, the HV's cardinality (``em.hv_card``; 2, the paper's binary HV, by default):
        :func:`with_hv_card` of the binary prior.
    Returns:
      ``DDN`` with cpts of shapes (5,5,5,11,K), (11,11,5,11,K), (2,2,5,11,K), (2,2,5,11,K).
    Raises:
      ValueError: if a constant is out of its range (``agent.p`` not in [0, 1], ...).
    """
    constants = p if isinstance(p, PriorConstants) else PriorConstants(p=p)
    tables = tuple(np.repeat(t[..., None], N_HV, axis=-1) for t in _paper_prior_np(constants))
    _validate_tables_np(tables, None, atol=1e-6, where="paper_prior")
    dtype = jnp.result_type(float) if dtype is None else dtype
    prior = DDN(
        cpts=tuple(jnp.asarray(t, dtype=dtype) for t in tables),
        hv=jnp.zeros(HV_SHAPE, dtype=dtype),
        parents=jnp.zeros(4, dtype=bool),
        children=jnp.zeros(4, dtype=bool),
    )
    return with_hv_card(prior, hv_card)


HV_CARDS = (2, 3)  # the HV cardinalities the engine builds (em.hv_card)
TWO_HV_CARD = 4
"""K = 4 is the joint layout of **two binary HVs** (``em.max_hidden = 2``, issue 24): slot
``j = h1 + 2 h2`` holds ``(HV1, HV2) = (h1, h2)``, ``hv[..., j - 1] = P(j | x) = P(h1 | x) P(h2 | x)``,
and a CPT's slice j is the child's table given the HVs it is a child of (:func:`two_hv_joint`). Every
inference function reads it as an HV of four values, so the predictive, policy, planner, surprise
tables and model world need no code of their own. :func:`two_hv_marginals` gives back P(h1), P(h2)."""


def hv_card(model: DDN) -> int:
    """K, the cardinality of the model's HV: the last axis of its CPTs (static under jit)."""
    return int(model.cpts[0].shape[-1])


def with_hv_card(model: DDN, k: int) -> DDN:
    """A model without an HV (``hv == 0``, equal h slices) given an HV of cardinality ``k``.

    ``k = 2`` (or the model's own K) returns ``model`` itself; otherwise every CPT's h = 0 slice is
    repeated k times and ``hv`` becomes zeros of shape [..., 5, 11, 2, 2, k - 1] (no HV: P(HV = 0) = 1).
    Host- or trace-side; any leading batch axes.

    Args:
      model: a DDN with a binary HV slot and no HV (the prior: paper, file or phase 1).
      k: int in :data:`HV_CARDS`, or :data:`TWO_HV_CARD` (the slots of two binary HVs, ``em.max_hidden = 2``).
    Raises:
      ValueError: ``k`` not in :data:`HV_CARDS` or 4.
    """
    if int(k) not in HV_CARDS + (TWO_HV_CARD,):
        raise ValueError(f"em.hv_card must be one of {HV_CARDS}, got {k!r}")
    if int(k) == hv_card(model):
        return model
    cpts = tuple(jnp.repeat(t[..., :1], int(k), axis=-1) for t in model.cpts)
    base = model.hv if hv_card(model) == N_HV else model.hv[..., 0]
    return model._replace(cpts=cpts, hv=jnp.zeros(base.shape + (int(k) - 1,), base.dtype))


def two_hv_joint(p1, p2) -> Array:
    """``hv`` of the joint layout (:data:`TWO_HV_CARD`) from the two HVs' tables, independent given x_t:
    ``[P(1 | x), P(2 | x), P(3 | x)] = [p1 (1 - p2), (1 - p1) p2, p1 p2]`` (j = h1 + 2 h2).

    Args:
      p1, p2: float[..., 5, 11, 2, 2], ``P(HV1 = 1 | x)`` and ``P(HV2 = 1 | x)``.
    Returns:
      float[..., 5, 11, 2, 2, 3].
    """
    return jnp.stack([p1 * (1.0 - p2), (1.0 - p1) * p2, p1 * p2], axis=-1)


def two_hv_marginals(hv) -> tuple[Array, Array]:
    """``(P(HV1 = 1 | x), P(HV2 = 1 | x))`` of a joint-layout ``hv`` float[..., 3] (:func:`two_hv_joint`):
    ``P(h1 = 1) = P(j = 1) + P(j = 3)``, ``P(h2 = 1) = P(j = 2) + P(j = 3)``. Host- or trace-side."""
    return hv[..., 0] + hv[..., 2], hv[..., 1] + hv[..., 2]


def hv_weights(ph, k: int) -> list:
    """``[P(HV=0 | x), ..., P(HV=K-1 | x)]`` from a gathered ``hv`` entry: K arrays.

    ``k = 2``: ``ph`` is ``P(HV=1 | x)`` and the weights are ``[1 - ph, ph]``; ``k > 2``: ``ph`` has a
    last axis of k - 1 (P(HV = 1..K-1)) and the weights are ``[1 - sum(ph), ph[..., 0], ...]``.
    """
    if k == N_HV:
        return [1.0 - ph, ph]
    return [1.0 - jnp.sum(ph, axis=-1)] + [ph[..., j] for j in range(k - 1)]


def mix(by_h, ph):
    """``sum_h P(HV=h | x) by_h[h]`` (SPEC §2): the HV-marginal of per-value quantities.

    Args:
      by_h: a sequence of K arrays (the quantity given HV = h), broadcastable with ``ph``'s leading axes.
      ph: the gathered ``hv`` entry (see :func:`hv_weights`; a last axis of K - 1 when K > 2).
    Returns:
      ``by_h[0] * (1 - ph) + by_h[1] * ph`` when K = 2 (the binary formula, the same bits), else
      ``by_h[0] * P(HV=0) + by_h[1] * P(HV=1) + ...`` left to right.
    """
    k = len(by_h)
    if k == N_HV:
        return by_h[0] * (1.0 - ph) + by_h[1] * ph
    w = hv_weights(ph, k)
    out = by_h[0] * w[0]
    for j in range(1, k):
        out = out + by_h[j] * w[j]
    return out


def active_probability(model: DDN) -> Array:
    """``P(HV_t != 0 | x_t)`` over the full joint of x_t, float[..., 5, 11, 2, 2]: ``hv`` itself for a
    binary HV (``P(HV = 1)``), the sum over the HV's non-zero values otherwise. The tables and the
    claims (SPEC §7: claim 3) read this: "the hidden variable is active at x"."""
    return model.hv if hv_card(model) == N_HV else jnp.sum(model.hv, axis=-1)


def check_ddn(model: DDN, atol: float = 1e-5) -> None:
    """Host-side validation of a DDN (any leading batch axes, e.g. a stack of seeds).

    Checks the shapes (SPEC §2), that every CPT entry is finite and in [0, 1], that every column
    ``cpts[X][:, x_prev, sf, sa, h]`` sums to 1, that ``hv`` is in [0, 1], that the masks are
    bool[4], that a non-child X has equal h slices and that ``hv`` is constant along the axes of
    non-parent variables (all within ``atol``).

    Args:
      model: a ``DDN`` (concrete arrays; not for use under ``jit``).
      atol: absolute tolerance.
    Raises:
      ValueError: naming the offending table.
    """
    if not isinstance(model, DDN):
        raise ValueError(f"check_ddn expects a DDN, got {type(model).__name__}")
    if len(model.cpts) != 4:
        raise ValueError(
            f"DDN table cpts: expected 4 tables (D, HA, BT, TVF), got {len(model.cpts)}"
        )
    _validate_tables_np(model.cpts, model.hv, atol=atol, where="DDN")
    batch = np.shape(model.cpts[0])[:-5]
    masks = {}
    for name in ("parents", "children"):
        m = np.asarray(getattr(model, name))
        if m.shape != batch + (4,) or m.dtype != np.bool_:
            raise ValueError(
                f"DDN mask {name}: expected bool{list(batch + (4,))}, got {m.dtype}{list(m.shape)}"
            )
        masks[name] = m.reshape(-1, 4)
    n = masks["children"].shape[0]
    k = hv_card(model)
    for i, (name, t) in enumerate(zip(OBS_NAMES, model.cpts, strict=True)):
        t = np.asarray(t, dtype=np.float64).reshape((n,) + CPT_SHAPES[i][:-1] + (k,))
        gap = np.abs(t[..., 1:] - t[..., :1]).reshape(n, -1).max(axis=1)
        bad = (~masks["children"][:, i]) & (gap > atol)
        if bad.any():
            raise ValueError(
                f"DDN table cpts[{name}]: {name} is not an HV child but an h >= 1 slice differs from "
                f"h=0 by {gap[bad].max():.3g} (model {int(np.argmax(bad))} of the batch)"
            )
    hv = np.asarray(model.hv, dtype=np.float64).reshape((n,) + HV_SHAPE + (-1,))
    for i, name in enumerate(OBS_NAMES):
        spread = (hv.max(axis=1 + i) - hv.min(axis=1 + i)).reshape(n, -1).max(axis=1)
        bad = (~masks["parents"][:, i]) & (spread > atol)
        if bad.any():
            raise ValueError(
                f"DDN table hv: {name} is not an HV parent but P(HV=1 | .) varies along {name} by "
                f"{spread[bad].max():.3g} (model {int(np.argmax(bad))} of the batch)"
            )


def with_hidden_variable(model: DDN, parents, children) -> DDN:
    """Set the HV parent / child masks (SPEC §4 XM structure); the tables are left unchanged.

    Args:
      model: a ``DDN``.
      parents: bool[4] over (D, HA, BT, TVF) at t.
      children: bool[4] over (D, HA, BT, TVF) at t+1.
    Returns:
      the ``DDN`` with the new masks.
    """
    return model._replace(
        parents=jnp.asarray(parents).astype(bool), children=jnp.asarray(children).astype(bool)
    )


# --------------------------------------------------------------------------------------------
# Inference (jit / vmap-able)
# --------------------------------------------------------------------------------------------


def hv_probability(model: DDN, x) -> Array:
    """``P(HV_t = 1 | x_t) = hv[x_t]`` (SPEC §2; depends only on the HV parents by construction).

    Args:
      model: a ``DDN``.
      x: int32[4], the observation x_t ordered (D, HA, BT, TVF).
    Returns:
      float scalar (K > 2: float[K - 1], ``P(HV_t = k | x_t)`` for k = 1..K-1).
    """
    x = jnp.asarray(x)
    return model.hv[x[0], x[1], x[2], x[3]]


def _hv_weights(model: DDN, x) -> Array:
    """``[P(HV=0 | x), ..., P(HV=K-1 | x)]``, float[K]."""
    return jnp.stack(hv_weights(hv_probability(model, x), hv_card(model)))


def transition_columns(model: DDN, x) -> tuple:
    """The CPT columns of the observed x_t, gathered once per step.

    ``C_X[x', sf, sa, h] = cpts[X][x', x_{t,X}, sf, sa, h]``.

    Args:
      model: a ``DDN``.
      x: int32[4], x_t ordered (D, HA, BT, TVF).
    Returns:
      tuple of 4 arrays, shapes [5,5,11,2], [11,5,11,2], [2,5,11,2], [2,5,11,2].
    """
    x = jnp.asarray(x)
    return tuple(t[:, x[i]] for i, t in enumerate(model.cpts))


def predictive(model: DDN, x, action) -> tuple:
    """Predictive marginals ``P(X' | x_t, a) = sum_h P(h | x_t) cpts[X][:, x_{t,X}, sf, sa, h]``.

    Used by the observation surprise test (SPEC §3). Since the X_{t+1} are independent given
    (x_t, a, h), these are exactly the marginals of ``predictive_joint``.

    Args:
      model: a ``DDN``.
      x: int32[4], x_t ordered (D, HA, BT, TVF).
      action: int32[2], (sf, sa).
    Returns:
      tuple of 4 probability vectors, shapes [5], [11], [2], [2].
    """
    x = jnp.asarray(x)
    action = jnp.asarray(action)
    w = _hv_weights(model, x)  # (2,)
    return tuple(
        jnp.sum(t[:, x[i], action[0], action[1], :] * w, axis=-1) for i, t in enumerate(model.cpts)
    )


def predictive_joint(model: DDN, x, action) -> Array:
    """Predictive joint of the next observation (SPEC §2 "MEU", paper §5.1.1).

    ``P(x' | x_t, a) = sum_h P(HV=h | x_t) prod_X cpts[X][x'_X, x_{t,X}, sf, sa, h]``, a mixture
    of two product distributions (one product when ``P(HV=1 | x_t) = 0``).

    Args:
      model: a ``DDN``.
      x: int32[4], x_t ordered (D, HA, BT, TVF).
      action: int32[2], (sf, sa).
    Returns:
      float[5, 11, 2, 2] over (D', HA', BT', TVF'), summing to 1.
    """
    x = jnp.asarray(x)
    action = jnp.asarray(action)
    c_d, c_ha, c_bt, c_tvf = (t[:, x[i], action[0], action[1], :] for i, t in enumerate(model.cpts))
    per_h = (
        c_d[:, None, None, None, :]
        * c_ha[None, :, None, None, :]
        * c_bt[None, None, :, None, :]
        * c_tvf[None, None, None, :, :]
    )  # (5, 11, 2, 2, h)
    return jnp.sum(per_h * _hv_weights(model, x), axis=-1)


class StepTables(NamedTuple):
    """Per-model tables for the step loop, computed once per epoch (the model is fixed in an epoch).

    Gathering a contiguous row of these per step replaces contracting the CPT columns every step
    (the same numbers: each entry is the same sum over x', only computed once).
    """

    depth: Array  # float[5, 5, 11, 2]   E[-2 D' | D_t=d, sf, sa, h]
    heading: Array  # float[11, 5, 11, 2]  E[-|HA'-5| | HA_t=ha, sf, sa, h]
    bt0: Array  # float[2, 5, 11, 2]   P(BT'=0 | BT_t=bt, sf, sa, h)
    tvf1: Array  # float[2, 5, 11, 2]   P(TVF'=1 | TVF_t=tvf, sf, sa, h)
    columns: tuple  # 4 arrays [n_X(prev), 5, 11, 2, n_X(next)]: cpts with x' moved last
    hv: Array  # float[5, 11, 2, 2]   P(HV=1 | x_t)


def step_tables(model: DDN, w: _u.Utility = _u.PAPER_UTILITY) -> StepTables:
    """Expected-utility terms and transposed CPTs of a model (SPEC §2 "MEU").

    ``depth[d, a, h] = sum_{d'} w_D d' T_D[d', d, a, h]``,
    ``heading[ha, a, h] = sum_{ha'} w_HA |ha' - 5| T_HA[ha', ha, a, h]`` (w_D = -2, w_HA = -1),
    ``bt0 = T_BT[0]``, ``tvf1 = T_TVF[1]``.

    Args:
      model: a ``DDN``.
      w: the utility weights (static).
    Returns:
      a :class:`StepTables`.
    """
    c_d, c_ha, c_bt, c_tvf = model.cpts
    dt = c_d.dtype
    w_d = w.depth * np.arange(N_D)
    w_ha = w.heading * np.abs(np.arange(N_HA) - _u.HA_CENTRE)
    # Sums over x' (the major axis) as unrolled multiply-adds of contiguous slices: XLA:CPU emits a
    # major-axis reduction as a strided scalar loop (96 vs 7.8 us per seed-epoch, docs/performance.md).
    depth = sum(jnp.asarray(w_d[i], dt) * c_d[i] for i in range(N_D))
    heading = sum(jnp.asarray(w_ha[i], dt) * c_ha[i] for i in range(N_HA))
    return StepTables(
        depth=depth, heading=heading,
        bt0=c_bt[0], tvf1=c_tvf[1],
        columns=tuple(jnp.moveaxis(t, 0, -1) for t in model.cpts), hv=model.hv,
    )


def expected_utility_from_tables(tables: StepTables, x, w: _u.Utility = _u.PAPER_UTILITY) -> Array:
    """``EU[sf, sa]`` of the observed x_t from precomputed :class:`StepTables` (see
    :func:`expected_utility` for the maths; ``tables`` must come from ``step_tables(model, w)``).
    float[5, 11]."""
    x = jnp.asarray(x)
    good = tables.depth[x[0]] + tables.heading[x[1]] + w.tvf * tables.tvf1[x[3]]
    p_bt0 = tables.bt0[x[2]]
    eu_h = p_bt0 * good + (1.0 - p_bt0) * w.bump  # (5, 11, 2) over (sf, sa, h)
    ph = tables.hv[x[0], x[1], x[2], x[3]]
    eu = mix([eu_h[..., h] for h in range(eu_h.shape[-1])], ph)
    return eu - jnp.asarray(w.tables().energy, dtype=eu.dtype)


def predictive_from_tables(tables: StepTables, x, action) -> tuple:
    """Predictive marginals ``P(X' | x_t, a)`` from :class:`StepTables` (see :func:`predictive`)."""
    x = jnp.asarray(x)
    ph = tables.hv[x[0], x[1], x[2], x[3]]
    return tuple(
        mix([c[x[i], action[0], action[1], h] for h in range(c.shape[-2])], ph)
        for i, c in enumerate(tables.columns)
    )


def predictive_by_hv_from_tables(tables: StepTables, x, action) -> tuple:
    """Per-HV predictive columns ``T_X[:, x_X, a, h]`` as 4 arrays [K (h), n_X] and the gathered ``hv``
    entry (``P(HV=1|x)``; K > 2: float[K - 1])."""
    x = jnp.asarray(x)
    ph = tables.hv[x[0], x[1], x[2], x[3]]
    return tuple(c[x[i], action[0], action[1]] for i, c in enumerate(tables.columns)), ph


def expected_utility(model: DDN, x, w: _u.Utility = _u.PAPER_UTILITY) -> Array:
    """Expected utility of all 55 joint actions (paper §5.1.1 eq:MEU, SPEC §2), exact, factorised.

    Given HV = h the next observation variables are independent, and the utility
    (eq:utility_function) is ``1[BT'=0] (w_D D' + w_HA |HA'-5| + w_TVF TVF') + w_BT 1[BT'=1] - E(a)``
    (paper: w = (-2, -1, 10, -10)), so::

        E[U | x_t, a, h] = P(BT'=0 | h) (E[w_D D' | h] + E[w_HA |HA'-5| | h] + w_TVF P(TVF'=1 | h))
                           + P(BT'=1 | h) w_BT
        EU(a) = sum_h P(HV=h | x_t) E[U | x_t, a, h] - E_SF(sf) - E_SA(sa),

    with every expectation taken under the CPT columns of x_t. This is exactly
    ``sum_{x'} P(x' | x_t, a) U(x', a)`` over the 220 outcomes without materialising the
    220 x 55 joint (elementwise products and sums only). In the step loop the per-variable
    expectations are computed once per epoch (:func:`step_tables`).

    Args:
      model: a ``DDN``.
      x: int32[4], x_t ordered (D, HA, BT, TVF).
      w: the utility weights (static).
    Returns:
      float[5, 11], ``EU[sf, sa]``.
    """
    return expected_utility_from_tables(step_tables(model, w), x, w)


def _first_max(a: tuple, b: tuple) -> tuple:
    """The larger of two (EU, flat index) pairs; of equal EU the lower index (a total order, so the
    reduction's result does not depend on the order XLA combines the pairs in)."""
    (va, ia), (vb, ib) = a, b
    take_b = (vb > va) | ((vb == va) & (ib < ia))
    return jnp.where(take_b, vb, va), jnp.where(take_b, ib, ia)


def argmax_action(eu) -> tuple:
    """MEU decision from an EU table: ``a* = argmax EU``, ties to the lowest flat index sf*11+sa.

    Computed as one reduction of (EU, index) pairs under :func:`_first_max`, which reads every EU
    entry once: XLA fuses the EU table's computation into the reduction that consumes it, and the
    maximum followed by a search for its lowest index (two reductions, this function until
    2026-12-23) computed every EU entry twice. The result is the same as ``jnp.argmax`` and
    ``jnp.max`` (EU is never NaN), bit for bit.

    Args:
      eu: float[..., 5, 11], ``EU[sf, sa]``.
    Returns:
      ``(action, meu)``: int32[..., 2] (sf, sa) and float[...] ``EU(a*)``.
    """
    eu = jnp.asarray(eu)
    flat = eu.reshape(eu.shape[:-2] + (N_ACTIONS,))
    index = jnp.broadcast_to(jnp.arange(N_ACTIONS, dtype=jnp.int32), flat.shape)
    init = (jnp.array(-jnp.inf, flat.dtype), jnp.array(N_ACTIONS, jnp.int32))
    meu, idx = jax.lax.reduce((flat, index), init, _first_max, (flat.ndim - 1,))
    action = jnp.stack([idx // N_SA, idx % N_SA], axis=-1).astype(jnp.int32)
    return action, meu


class Policy(NamedTuple):
    """The decision of every state x_t under one model (eq:MEU): a lookup table for an epoch.

    The model is fixed during an epoch and the decision depends on x_t only, so the 220 decisions
    are computed once (:func:`policy_table`; with a planning horizon H > 1
    :func:`acslwl_jax.model.planning.policy_of`) and the step loop gathers its row. Leading axes
    (5, 11, 2, 2) are x_t = (D, HA, BT, TVF); a seed axis comes first when vmapped.
    """

    action: Array  # int32[5, 11, 2, 2, 2]: a*(x_t) = (sf, sa), ties to the lowest flat index
    # float[5, 11, 2, 2]: EU_1(a*(x_t)), the chosen action's expected immediate utility, the
    # prediction C_U is scored against (SPEC §5); MEU(x_t) = max_a EU(a) when the horizon is 1.
    meu: Array


def eu_table(tables: StepTables, w: _u.Utility = _u.PAPER_UTILITY) -> Array:
    """``EU_1[x_t, a]`` of every state and action, float[5, 11, 2, 2, 5, 11] (d, ha, bt, tvf, sf, sa):
    each row the EU table :func:`expected_utility_from_tables` gives for that x_t (same bits)."""
    # The EU rows of all 220 states at once, by broadcasting over x_t = (d, ha, bt, tvf) the same
    # elementwise operations, in the same order, as expected_utility_from_tables (same bits), one
    # HV value at a time (contiguous slices).
    def eu_given(h):
        good = (tables.depth[:, None, None, None, ..., h] + tables.heading[None, :, None, None, ..., h]
                + (w.tvf * tables.tvf1[..., h])[None, None, None, :])  # [5, 11, 1, 2, 5, 11]
        p_bt0 = tables.bt0[None, None, :, None, ..., h]  # [1, 1, 2, 1, 5, 11]
        return p_bt0 * good + (1.0 - p_bt0) * w.bump  # [5, 11, 2, 2, 5, 11]

    k = tables.bt0.shape[-1]
    ph = tables.hv[..., None, None] if k == N_HV else tables.hv[..., None, None, :]
    eu = mix([eu_given(h) for h in range(k)], ph)
    return eu - jnp.asarray(w.tables().energy, dtype=eu.dtype)


def eu_by_action(tables: StepTables, w: _u.Utility = _u.PAPER_UTILITY) -> Array:
    """``EU_1[a, x_t]`` with the action first, float[55, 5, 11, 2, 2] (``a = sf * 11 + sa``; d, ha, bt,
    tvf): the entries of :func:`eu_table`, by the same elementwise operations in the same order (the
    same bits), laid out so that :func:`argmax_by_action` reads 55 contiguous slices of the 220 states.
    (With the actions last, XLA:CPU fuses the EU computation into the scalar loop of the argmax
    reduction: 2x slower for the policy table, docs/performance.md.)"""
    def by_h_action(t):  # [X, 5, 11, K] -> [K, 55, X]
        return jnp.transpose(t.reshape(t.shape[0], N_ACTIONS, t.shape[-1]), (2, 1, 0))

    depth, heading, bt0, tvf1 = (by_h_action(t) for t in (tables.depth, tables.heading, tables.bt0, tables.tvf1))

    def eu_given(h):
        good = (depth[h][:, :, None, None, None] + heading[h][:, None, :, None, None]
                + (w.tvf * tvf1[h])[:, None, None, None, :])  # [55, 5, 11, 1, 2]
        p_bt0 = bt0[h][:, None, None, :, None]  # [55, 1, 1, 2, 1]
        return p_bt0 * good + (1.0 - p_bt0) * w.bump  # [55, 5, 11, 2, 2]

    k = tables.bt0.shape[-1]
    eu = mix([eu_given(h) for h in range(k)], tables.hv[None])
    energy = jnp.asarray(w.tables().energy, dtype=eu.dtype).reshape(N_ACTIONS, 1, 1, 1, 1)
    return eu - energy


def argmax_by_action(eu) -> tuple:
    """:func:`argmax_action` of an EU table with the action first (float[55, ...], :func:`eu_by_action`):
    ``(action int32[..., 2], meu float[...])``, bit for bit.

    An elementwise maximum over the 55 slices, as a balanced tree of pairwise choices between
    neighbouring runs of actions (6 levels, not a chain of 54: a fused chain that deep makes deep
    code for XLA to emit): the right run wins only with a strictly larger EU, so of equal EU the
    lowest flat index wins (SPEC §2), and MEU is the EU of that action.
    """
    pairs = [(eu[a], jnp.full(eu.shape[1:], a, jnp.int32)) for a in range(eu.shape[0])]
    while len(pairs) > 1:
        merged = []
        for (va, ia), (vb, ib) in zip(pairs[0::2], pairs[1::2], strict=False):  # a's indices are below b's
            take = vb > va
            merged.append((jnp.where(take, vb, va), jnp.where(take, ib, ia)))
        pairs = merged + pairs[len(merged) * 2:]  # an odd run out joins the next level as it is
    best, index = pairs[0]
    return jnp.stack([index // N_SA, index % N_SA], axis=-1).astype(jnp.int32), best


def policy_table(tables: StepTables, w: _u.Utility = _u.PAPER_UTILITY) -> Policy:
    """:class:`Policy` of the model behind ``tables`` (``step_tables(model, w)``): for every x_t,
    ``a*(x_t) = argmax_a EU(a | x_t)`` and ``MEU(x_t)`` (eq:MEU), each entry the same EU row as
    :func:`expected_utility_from_tables` gives for that x_t (:func:`eu_by_action`, the same bits as
    ``argmax_action(eu_table(tables, w))``)."""
    return Policy(*argmax_by_action(eu_by_action(tables, w)))


def policy_of(model: DDN, w: _u.Utility = _u.PAPER_UTILITY) -> Policy:
    """:class:`Policy` of a model (:func:`policy_table` of its :func:`step_tables`)."""
    return policy_table(step_tables(model, w), w)


def lookup(policy: Policy, x) -> tuple:
    """``(a*(x_t), MEU(x_t))`` of one observation from a :class:`Policy`: int32[2], float scalar."""
    return policy.action[x[0], x[1], x[2], x[3]], policy.meu[x[0], x[1], x[2], x[3]]


def select_action(model: DDN, x, w: _u.Utility = _u.PAPER_UTILITY) -> tuple:
    """MEU action (paper §5.1.1 eq:MEU): ``a* = argmax_a EU(a)``, ``MEU(t) = EU(a*)``.

    Ties go to the lowest flat index ``sf * 11 + sa`` (SPEC §2).

    Args:
      model: a ``DDN``.
      x: int32[4], x_t ordered (D, HA, BT, TVF).
      w: the utility weights (static).
    Returns:
      ``(action, meu)``: int32[2] (sf, sa) and a float scalar.
    """
    return argmax_action(expected_utility(model, x, w))
