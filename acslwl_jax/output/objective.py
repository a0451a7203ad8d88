"""The objectives of the design-space search (``acslwl-search``, issues #15 and #25).

Every objective is a named function of a run's claim records (``summary["claims"]``: a list of
``{id, name, verdict, statistic, lo, hi, n, measure, ...}``, ``output/claims.py``) with a fixed
direction; :data:`OBJECTIVES` lists them, and a study (``conf/search/*.yaml``, ``objectives:``)
names one (single-objective) or several (multi-objective, e.g. NSGA-II). Every value is finite (an
Optuna value must be), a missing or undetermined claim gives the worst value stated below.

* ``claims_held`` (maximise): how many claims hold, ``#{i : verdict_i = holds}`` in [0, 8].
* ``detour_margin`` (maximise): the learning-to-detour margin, read from the bounds of claims 6 and 7
  (fewer bumps after learning; the target reached before and after)::

      detour_margin = min(m_6, m_7),   m_6 = tanh(-hi_6),   m_7 = 2 (lo_7 - 0.5),

  ``hi_6`` the upper end of the 95 % interval of the mean paired bump difference (after - before),
  ``lo_7`` the Wilson lower bound of the smaller reach rate; each ``m_i`` in [-1, 1] is capped at 0
  when its claim does not hold (claim 6 also needs the fence steps to drop, which its record's
  interval does not carry), and is -1 when the claim is undetermined or has no interval. So
  ``detour_margin > 0`` exactly when claims 6 and 7 both hold, and it grows with the smaller margin.
  (The form ``min(-hi_6, lo_7 - 0.5)`` has the same sign; tanh and the factor 2 put both margins on
  one scale, as in ``claim_margin``.)
* ``false_detection`` (minimise): the no-fence false-detection rate, claim 0's statistic (the share
  of seeds with a latent event in the no-fence control); 1 (the worst) when the run has no control.
* ``objective`` (maximise): the scalar of the first search, ``#{claims that hold}`` plus a tie-break
  in [0, 1) from how far each claim is from its threshold::

      objective = #{claims that hold} + 0.999 * (1 + mean_i m_i) / 2,     m_i in [-1, 1],

  with ``m_i`` the claim's signed margin (positive on the holding side), clipped to [-1, 1]:

  * rate claims (1, 2, 3, 7; verdict "Wilson lower bound > 0.5"): ``m = 2 (lo - 0.5)``;
  * claim 0 (verdict "Wilson upper bound of the no-fence detection rate <= 0.10",
    ``claims.SPECIFICITY_MAX``): ``m = (0.10 - hi) / 0.10``;
  * claim 4 (verdict "the median difference's lower bound > 0.05", ``claims.BT_EFFECT``):
    ``m = 2 (lo - 0.05)``;
  * paired-difference claims (5, 6; verdict "the difference is below 0 with 95 % confidence"):
    ``m = tanh(-hi)`` (hi: the upper end of the difference's 95 % interval);
  * an undetermined claim, or one without an interval: ``m = -1``.

  So a trial that holds more claims always ranks higher, and among equals the one whose claims are
  nearer to holding (or hold by more) ranks higher.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from typing import NamedTuple

from acslwl_jax.output.claims import BT_EFFECT, SPECIFICITY_MAX

RATE_CLAIMS = (1, 2, 3, 7)
DIFFERENCE_CLAIMS = (5, 6)
N_CLAIMS = 8  # claims 0..7


def claim_margin(claim: Mapping) -> float:
    """Signed margin of one claim record (``{id, verdict, statistic, lo, hi, ...}``), in [-1, 1]."""
    if claim.get("verdict") == "undetermined":
        return -1.0
    cid, lo, hi = int(claim["id"]), claim.get("lo"), claim.get("hi")

    def ok(v):
        return v is not None and math.isfinite(float(v))

    if cid == 0 and ok(hi):
        m = (SPECIFICITY_MAX - float(hi)) / SPECIFICITY_MAX
    elif cid == 4 and ok(lo):
        m = 2.0 * (float(lo) - BT_EFFECT)
    elif cid in RATE_CLAIMS and ok(lo):
        m = 2.0 * (float(lo) - 0.5)
    elif cid in DIFFERENCE_CLAIMS and ok(hi):
        m = math.tanh(-float(hi))
    else:
        return -1.0
    return max(-1.0, min(1.0, m))


def n_holding(claims: Iterable[Mapping]) -> int:
    """How many claims hold."""
    return sum(1 for c in claims if c.get("verdict") == "holds")


def objective(claims: Iterable[Mapping]) -> float:
    """The search objective of a run's ``summary["claims"]`` (see the module docstring).

    Args:
      claims: the claim records (``output.claims.as_records`` / ``summary.json["claims"]``).
    Returns:
      a float in [0, 9): the number of holding claims plus a tie-break in [0, 1).
    """
    claims = list(claims)
    margins = [claim_margin(c) for c in claims]
    margins += [-1.0] * (N_CLAIMS - len(margins))  # a missing claim counts as far from holding
    tie = 0.999 * (1.0 + sum(margins) / len(margins)) / 2.0
    return float(n_holding(claims) + tie)


def _by_id(claims: Iterable[Mapping], cid: int) -> Mapping | None:
    return next((c for c in claims if int(c.get("id", -1)) == cid), None)


def _capped_margin(claim: Mapping | None) -> float:
    """``claim_margin`` capped at 0 unless the claim holds; -1 for a missing claim."""
    if claim is None:
        return -1.0
    m = claim_margin(claim)
    return m if claim.get("verdict") == "holds" else min(m, 0.0)


def claims_held(claims: Iterable[Mapping]) -> float:
    """The number of claims that hold (maximise)."""
    return float(n_holding(claims))


def detour_margin(claims: Iterable[Mapping]) -> float:
    """``min(m_6, m_7)`` of the module docstring, in [-1, 1] (maximise); > 0 iff claims 6 and 7 hold."""
    claims = list(claims)
    return float(min(_capped_margin(_by_id(claims, 6)), _capped_margin(_by_id(claims, 7))))


def false_detection(claims: Iterable[Mapping]) -> float:
    """Claim 0's statistic, the no-fence false-detection rate in [0, 1] (minimise); 1 without one."""
    c0 = _by_id(list(claims), 0)
    stat = None if c0 is None else c0.get("statistic")
    if stat is None or not math.isfinite(float(stat)):
        return 1.0
    return float(stat)


class Objective(NamedTuple):
    """A search objective: ``fn(claims) -> float`` (finite) and the direction Optuna optimises."""

    fn: Callable[[Iterable[Mapping]], float]
    direction: str  # maximize | minimize
    about: str


#: The objectives a study may name (``conf/search/*.yaml``: ``objectives: {name: direction}``).
OBJECTIVES: dict[str, Objective] = {
    "claims_held": Objective(claims_held, "maximize", "number of claims that hold"),
    "detour_margin": Objective(detour_margin, "maximize", "learning-to-detour margin min(tanh(-hi_6), "
                               "2 (lo_7 - 0.5)), > 0 iff claims 6 and 7 hold"),
    "false_detection": Objective(false_detection, "minimize", "no-fence false-detection rate (claim 0's statistic)"),
    "objective": Objective(objective, "maximize", "claims that hold + a margin tie-break in [0, 1)"),
}


def values(names: Iterable[str], claims: Iterable[Mapping]) -> list[float]:
    """The named objectives of one run's claim records, in order (each finite)."""
    claims = list(claims)
    out = [float(OBJECTIVES[n].fn(claims)) for n in names]
    if not all(math.isfinite(v) for v in out):  # pragma: no cover - every objective is bounded
        raise ValueError(f"non-finite objective values {out}")
    return out
