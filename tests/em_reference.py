"""Plain NumPy / Python-loop reference of Algorithm 1 (hard weighted EM), SPEC §5.

Written independently of ``acslwl_jax.model.em`` (no JAX, explicit loops over transitions and cells) so
that the tests can compare the vectorised engine with a literal reading of the specification:

* ``w_0 = 1``, ``w_i = 1 + |U_{i-1} - U_i|``; 1 at the first transition of an epoch (or after an
  invalid one); 0 where invalid;
* E-step 0: ``HV_i = 1[IP_HV_i > 0.5]``;
* M-step: ``P(HV=1 | pa) = (n1 + kappa/2) / (n + kappa)`` over the joint of the masked parents,
  0.5 where ``n = 0``; child columns ``(n + kappa T0) / (sum n + kappa)``, T0 where ``sum n = 0``;
  the h=0 slice of a child stays T0 unless ``update_hv0``; non-children keep T0 in both slices;
* E-step t: ``argmax_h log P(h | pa_i) + sum_children log T_c[..., h]`` (floor 1e-12, ties -> 0);
* stop when the largest absolute parameter change is <= tol or after ``max_iters`` iterations.

Everything is float64.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

CARDS = (5, 11, 2, 2)
FLOOR = 1e-12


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
    s = math.log(max(p if h == 1 else 1.0 - p, FLOOR))
    for c in range(4):
        if children[c]:
            s += math.log(max(cpts[c][xni[c], xi[c], ai[0], ai[1], h], FLOOR))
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
