"""Phase 1: causal discovery from random interaction (SPEC §6.1; paper §4.1 and §5 phase 1).

The paper's first phase ("Learning to Detour Overall Process", 1.a-1.c):

1. *Random action execution* in the barrier-free world: every step draws the joint action
   (SF, SA) uniformly over the 5 x 11 categories and the continuous step uniformly inside them
   (:func:`collect`). An episode restarts at the start state when the target is reached or after
   ``t_max`` steps.
2. *Learning the DDN structure*:

   * the intratemporal graph ``G_0`` over the observation variables at t: a pair is dependent when
     the G-test of independence rejects at level ``phase1.alpha_dep``
     (``G = 2 N I(X;Y)``, chi-square with ``(|X|-1)(|Y|-1)`` degrees of freedom); a dependent pair
     is oriented by the entropy causal coefficient (paper eq. ``Coef_entropy``)::

         C(X, Y) = H(X) / log|X| - H(Y) / log|Y|,

     ``C(X, Y) > alpha_c  =>  X -> Y`` (Definition "Causal Coefficients", property 2: the larger
     C(X, Y), the more truthful X -> Y; after Janzing et al. (IGCI), a cause has the higher
     normalised entropy), ``|C| <= alpha_c`` leaves the direction undetermined
     (:func:`intratemporal_graph`);
   * the intertemporal parents of each ``Obs_{t+1}`` by forward selection on the normalised
     transfer entropy (paper eq. ``Transfer_Entr_norm``)::

         NormT_{(Act, O) -> Obs} = (H(Obs'|Obs) - H(Obs'|Obs, Act, O)) / H(Obs'|Obs),

     starting from ``{Obs_t}`` and adding, one at a time, the candidate (SF, SA or another
     observation variable at t) with the largest partial reduction
     ``(H(Obs'|Obs, S) - H(Obs'|Obs, S, c)) / H(Obs'|Obs)`` while it is ``>= phase1.min_gain``
     (:func:`subset_conditional_entropies`, :func:`forward_select`).
3. *CPT parameters* by MLE or MAP from counts over the learned parents (:func:`estimate_cpt`),
   laid out as the DDN's ``T_X[x', x, sf, sa, h]`` (SPEC §2).

All estimators are plug-in estimators from counts (natural logs). Counting is a scatter-add
(``jax.ops.segment_sum``) over a flat joint index; there is no Python loop over samples or steps.
Everything of one seed is one jit-able function (:func:`discover_seed`), vmapped over seeds by
:func:`acslwl_jax.engine.phase1.run_phase1`, which loops over seed chunks on the host (``experiment.chunk_size``).

Modules: :mod:`.estimators` (counts, entropies, transfer entropy), :mod:`.tests` (G-test,
chi-square, G_0), :mod:`.selection` (subset entropies, forward selection, CPT estimation),
:mod:`.batch` (random interaction, one seed, the batch, :func:`to_ddn`, phase-1 keys).
"""

from __future__ import annotations

from acslwl_jax.model.discovery.batch import (  # noqa: F401
    CANDIDATE_NAMES,
    PHASE1_FOLD,
    Hyper,
    Samples,
    SeedDiscovery,
    Static,
    analyse,
    collect,
    discover_batch,
    discover_seed,
    phase1_keys,
    to_ddn,
)
from acslwl_jax.model.discovery.estimators import (  # noqa: F401
    conditional_entropy,
    entropy_from_counts,
    entropy_of,
    joint_counts,
    mutual_information,
    norm_transfer_entropy,
    transfer_entropy,
)
from acslwl_jax.model.discovery.selection import (  # noqa: F401
    Selection,
    estimate_cpt,
    forward_select,
    subset_conditional_entropies,
)
from acslwl_jax.model.discovery.tests import (  # noqa: F401
    PAIRS,
    Intratemporal,
    chi2_sf,
    g_statistic,
    g_test,
    intratemporal_graph,
)
from acslwl_jax.vocab import ACTION_NAMES, OBS_NAMES  # noqa: F401

__all__ = [
    "ACTION_NAMES",
    "CANDIDATE_NAMES",
    "OBS_NAMES",
    "PAIRS",
    "PHASE1_FOLD",
    "Hyper",
    "Intratemporal",
    "Samples",
    "Selection",
    "SeedDiscovery",
    "Static",
    "collect",
    "conditional_entropy",
    "analyse",
    "discover_batch",
    "discover_seed",
    "entropy_from_counts",
    "entropy_of",
    "estimate_cpt",
    "forward_select",
    "chi2_sf",
    "g_statistic",
    "g_test",
    "intratemporal_graph",
    "joint_counts",
    "mutual_information",
    "norm_transfer_entropy",
    "phase1_keys",
    "subset_conditional_entropies",
    "to_ddn",
    "transfer_entropy",
]
