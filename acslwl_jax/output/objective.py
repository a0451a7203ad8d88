"""The objective of the design-space search (``+sweep=detour_search``, issue #15).

A trial's value is the number of the paper's claims (SPEC §7, ``output/claims.py``; claim 0, the
no-fence specificity, included) that **hold**, plus a tie-break in [0, 1) from how far each claim is
from its threshold::

    objective = #{claims that hold} + 0.999 * (1 + mean_i m_i) / 2,     m_i in [-1, 1],

with ``m_i`` the claim's signed margin (positive on the holding side), clipped to [-1, 1]:

* rate claims (1, 2, 3, 4, 7; verdict "Wilson lower bound > 0.5"): ``m = 2 (lo - 0.5)``;
* claim 0 (verdict "Wilson upper bound of the no-fence detection rate < 0.5"): ``m = 2 (0.5 - hi)``;
* paired-difference claims (5, 6; verdict "the difference is below 0 with 95 % confidence"):
  ``m = tanh(-hi)`` (hi: the upper end of the difference's 95 % interval);
* an undetermined claim, or one without an interval: ``m = -1``.

So a trial that holds more claims always ranks higher, and among equals the one whose claims are
nearer to holding (or hold by more) ranks higher. The value is a float for the Optuna sweeper.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

RATE_CLAIMS = (1, 2, 3, 4, 7)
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
        m = 2.0 * (0.5 - float(hi))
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


def run_value(out_dir, summary: Mapping | None = None) -> float | None:
    """The objective of a finished run: from ``summary`` or ``out_dir/summary.json``.

    This is what the Hydra task function returns, so that an Optuna sweep (``+sweep=detour_search``)
    can rank its trials; a skipped (already finished) job returns its stored value. None when the
    run has no claims (nothing to rank).
    """
    import json
    import pathlib

    if summary is None:
        path = pathlib.Path(out_dir) / "summary.json"
        if not path.exists():
            return None
        summary = json.loads(path.read_text())
    claims = summary.get("claims")
    return None if not claims else objective(claims)
