"""The data dictionary of the result tables: every column's description and unit, and the schema version.

``seeds.parquet`` and ``steps.parquet`` carry this dictionary in their parquet schema: each field's
metadata holds ``description`` and ``unit``, and the schema-level metadata holds
``acslwl.schema_version`` and ``acslwl.table`` (:func:`to_arrow`). ``docs/outputs.md`` is generated
from it (``python3 scripts/gen_output_docs.py``; ``tests/test_output_docs.py`` checks that the page is
up to date and that every column the engine writes is described here: an undescribed column fails).

Column names are a public format (DESIGN "Results are tidy tables"): rename or change the meaning of
a column only with a :data:`SCHEMA_VERSION` bump. Version 2: ``surprisal_*`` and
``visited_tv_either`` added; ``stopped`` / ``stop_epoch`` follow the default ``experiment.stop=stable``
and mean *converged* (a seed that reaches ``max_epochs`` without converging is never marked).
"""

from __future__ import annotations

import pyarrow as pa

from acslwl_jax.vocab import OBS_NAMES

SCHEMA_VERSION = "2"
VERSION_KEY = b"acslwl.schema_version"
TABLE_KEY = b"acslwl.table"

_VAR = {"D": "D (depth: distance-to-target category, 5 values)",
        "HA": "HA (heading angle to the target, 11 bins)",
        "BT": "BT (barrier tactile: a spike within tactile range, 2 values)",
        "TVF": "TVF (target in the visual field, 2 values)"}

# (description, unit). Units: "count", "step" (an index), "category" (a discrete value), "1"
# (dimensionless ratio or standardised statistic), "bool", "arena" (arena length units, as env.width),
# "nats" (natural-log likelihood), "utility" (the utility scale of SPEC §2), "probability".
SEED_COLUMN_DOCS: dict[str, tuple[str, str]] = {
    "seed": ("global seed index i (the seed's PRNG key is fold_in(PRNGKey(experiment.seed), i))", "index"),
    "epoch": ("epoch index, 0-based (epoch 0 is played with the initial DDN)", "index"),
    "epoch_active": ("the seed was still learning at the start of this epoch (not yet converged)", "bool"),
    "hv_active": ("the epoch was played with the hidden variable HV in the model", "bool"),
    "steps": ("executed steps of the epoch's episode (<= experiment.t_max)", "count"),
    "reached": ("the target was reached (D <= env.reach_radius) within the epoch", "bool"),
    "bumps": ("BarrierImpact activations (moves blocked by the fence) over the executed steps", "count"),
    "right_share": ("share of executed steps with a Step Aside to the right (SA > 5)", "1"),
    "aside_share": ("share of executed steps with any Step Aside (SA != 5)", "1"),
    "mean_forward": ("mean Step Forward category SF over executed steps", "category"),
    "n_latent": ("latent events: steps with C_U < 0 and IP_HV >= the detection threshold (SPEC §4)", "count"),
    "first_latent_step": ("step index of the first latent event; -1 when there was none", "step"),
    "detected": ("at least one latent event in the epoch (n_latent > 0)", "bool"),
    "related_set": ("the variables related to the HV at this epoch's latent events, joined by '+' "
                    "(e.g. 'D+BT'); 'none' when empty", "set"),
    "mean_abs_cu": ("mean |C_U| (utility surprise, eq:Utility_surprise) over executed steps", "1"),
    "mean_cu": ("mean signed C_U over executed steps", "1"),
    "hv_added": ("the HV was switched on at the end of this epoch (detection with related variables)", "bool"),
    "em_ran": ("EM ran at the end of this epoch", "bool"),
    "em_iterations": ("iterations of EM at the end of this epoch (0 when it did not run)", "count"),
    "em_loglik": ("final weighted complete-data log-likelihood of EM (0 when it did not run)", "nats"),
    "em_marginal_loglik": ("weighted marginal log-likelihood with the HV summed out (0 when EM did not "
                           "run)", "nats"),
    "cpt_change": ("largest absolute CPT entry change made at the end of this epoch", "probability"),
    "stopped": ("the seed converged at the end of this epoch or before (experiment.stop, SPEC §6; default "
                "stable: unchanged policy on the states visited in either of the last two epochs and "
                "visited_tv_either below experiment.epoch_tol); a seed that reaches experiment.max_epochs "
                "without converging is never marked", "bool"),
    "detect_epoch": ("per seed (repeated on every row): the epoch whose detection added the HV; -1 "
                     "when it never was", "index"),
    "structure_set": ("per seed (repeated on every row): the final HV parents = children joined by '+'; "
                      "'none' without HV", "set"),
}
SEED_COLUMN_DOCS.update({
    "visited_tv": ("visit-weighted mean total-variation distance between this epoch's fit and the previous "
                   "one over the HV table and child columns visited in both epochs (em.visited_tv, SPEC §6); "
                   "-1 when EM did not run", "probability"),
    "policy_change": ("share of the states visited in this or the previous epoch whose MEU action differs "
                      "between this epoch's fit and the previous one; -1 when EM did not run", "1"),
    "visited_tv_either": ("visit-weighted mean total-variation distance between this epoch's fit and the "
                          "previous one over the HV table and child columns visited in either epoch, each "
                          "weighted by its visits in both (em.visited_tv(either=True), the TV part of "
                          "experiment.stop=stable, SPEC §6); -1 when EM did not run", "probability"),
    "stop_metric": ("the experiment.stop rule's metric at the end of this epoch (stable: visited_tv_either, "
                    "the policy part is policy_change; visited_tv; cpt_change; policy_change); -1 when EM "
                    "did not run", "1"),
    "stop_epoch": ("per seed (repeated on every row): the epoch at whose end the seed converged "
                   "(experiment.stop, SPEC §6): its final epoch for the claims (SPEC §7); -1 when it never "
                   "converged (its final epoch is then the last one)", "index"),
    "fence_steps": ("executed steps with the agent centre still left of the fence (x below the spike "
                    "centres' mean x)", "count"),
})
_TARGET = {**{v: v for v in OBS_NAMES}, "CU": "|C_U| (utility surprise)"}
for _v, _name in _TARGET.items():
    _test = "|C_U| >= z_{1-alpha/2}" if _v == "CU" else "the per-step test rejects"
    SEED_COLUMN_DOCS[f"reject_share_{_v}"] = (f"share of executed steps where {_test} for {_name} "
                                              "(floor-invariant, SPEC §7)", "1")
    SEED_COLUMN_DOCS[f"n_impossible_{_v}"] = (f"executed steps whose observed {_name} outcome had model "
                                              "probability 0 before any floor (its C_S is set by the floors)",
                                              "count")
    SEED_COLUMN_DOCS[f"cs_median_{_v}"] = (f"median C_S of {_name} over executed steps whose outcome had "
                                           "positive model probability (floor-invariant; 0 without such a step)",
                                           "1")
    SEED_COLUMN_DOCS[f"cs_trimmed_{_v}"] = (f"10 % trimmed mean of C_S of {_name} over the same steps "
                                            "(scipy.stats.trim_mean convention; floor-invariant)", "1")
    _what = ("-log P_U(U(x_{t+1})) of the observed utility value" if _v == "CU"
             else f"-log p of the observed {_v}' outcome")
    SEED_COLUMN_DOCS[f"surprisal_{_v}"] = (f"mean surprisal {_what} over executed steps whose outcome had "
                                           "positive model probability (p before any floor: neither "
                                           "floor-dependent nor quantised; claim 5, SPEC §7); 0 without such a "
                                           "step (see n_impossible_" + _v + ")", "nats")
del _name, _test, _what
for _v in OBS_NAMES:
    SEED_COLUMN_DOCS[f"related_{_v}"] = (f"{_VAR[_v]} was related to the HV at this epoch's latent events",
                                         "bool")
    SEED_COLUMN_DOCS[f"reject_at_latent_{_v}"] = (f"per-step test rejections for {_v} at latent events",
                                                  "count")
    SEED_COLUMN_DOCS[f"pooled_z_{_v}"] = (f"pooled standardised statistic of {_v} over the latent events "
                                          "(surprise.test=pooled)", "1")
    SEED_COLUMN_DOCS[f"n_reject_{_v}"] = (f"per-step test rejections for {_v} at all executed steps", "count")
    SEED_COLUMN_DOCS[f"mean_cs_{_v}"] = (f"mean surprise coefficient C_S of {_v} over executed steps "
                                         "(|-log p - H(P)| / sqrt(V_I(P))); floor-dependent where an outcome "
                                         "had probability 0 (see cs_median_*)", "1")

STEP_COLUMN_DOCS: dict[str, tuple[str, str]] = {
    "seed": ("global seed index (only the first output.trace_seeds seeds are traced)", "index"),
    "epoch": ("epoch index, 0-based", "index"),
    "t": ("step index within the epoch, 0-based (every step up to experiment.t_max is a row)", "step"),
    "active": ("the step was executed (the episode had not ended); inactive rows are padding", "bool"),
    "x": ("agent centre x before the step", "arena"),
    "y": ("agent centre y before the step", "arena"),
    "x_next": ("agent centre x after the step", "arena"),
    "y_next": ("agent centre y after the step", "arena"),
    "sf": ("chosen Step Forward category SF (0..4)", "category"),
    "sa": ("chosen Step Aside category SA (0..10; 5 = no sideways move, > 5 to the right)", "category"),
    "forward": ("continuous forward move sent to the environment", "arena"),
    "aside": ("continuous sideways move sent to the environment", "arena"),
    "bumped": ("BarrierImpact activated: the move was blocked by the fence", "bool"),
    "utility": ("realised utility U(x_{t+1}, a_t)", "utility"),
    "meu": ("expected immediate utility EU_1 of the chosen action, the prediction C_U scores against: "
            "MEU(t) (agent.horizon = 1, the paper), else EU_1 of the action planned over the horizon", "utility"),
    "c_u": ("utility surprise coefficient C_U (eq:Utility_surprise): signed, < 0 when worse than expected",
            "1"),
    "ip_hv": ("IP_HV = P(HV=1 | C_U), the evidence for a latent cause", "probability"),
    "hv_prob": ("the model's P(HV=1 | x_t) (0 while the model has no HV); with em.hv_card=3 P(HV != 0 | x_t), with "
                "em.max_hidden=2 P(HV1 = 1 or HV2 = 1 | x_t)", "probability"),
    "latent": ("latent event: C_U < 0 and IP_HV >= the detection threshold (SPEC §4)", "bool"),
    "reached": ("target reached at the end of this step", "bool"),
}
for _v in OBS_NAMES:
    STEP_COLUMN_DOCS[_v] = (f"observation {_VAR[_v]} at t", "category")
for _v in OBS_NAMES:
    STEP_COLUMN_DOCS[f"{_v}_next"] = (f"observation {_v} at t+1", "category")
for _v in OBS_NAMES:
    STEP_COLUMN_DOCS[f"cs_{_v}"] = (f"surprise coefficient C_S of {_v} at this step", "1")
    STEP_COLUMN_DOCS[f"s_{_v}"] = (f"signed standardised information of {_v} at this step", "1")
    STEP_COLUMN_DOCS[f"p_{_v}"] = (f"two-sided p-value of the per-step test of {_v}: 2 Phi(-C_S)", "probability")
    STEP_COLUMN_DOCS[f"reject_{_v}"] = (f"the per-step test rejects H0 for {_v} at surprise.alpha", "bool")
del _v

TABLES = {"seeds": SEED_COLUMN_DOCS, "steps": STEP_COLUMN_DOCS}

# The arrays of cpts.npz: their axes (after the leading seed axis) and meaning. ``RunResult.cpt(name)``
# returns each as an xarray DataArray with these dimension names (categories as integer coordinates,
# ``variable`` as the observation names). X' is the value at t+1, X at t; SF, SA the decision categories.
_OBS_DIMS = tuple(OBS_NAMES)
CPT_DOCS: dict[str, tuple[tuple[str, ...], str]] = {
    "hv": (("seed", *_OBS_DIMS), "final P(HV_t = 1 | D_t, HA_t, BT_t, TVF_t) per seed (constant along the axes "
           "that are not HV parents; all 0 without HV); with em.hv_card=3, P(HV_t != 0 | ...)"),
    **{f"cpt_{v}": (("seed", f"{v}_next", v, "SF", "SA", "HV"),
                    f"final T_{v}[{v}', {v}, SF, SA, HV] = P({v}_t+1 = {v}' | {v}_t, SF, SA, HV) per seed "
                    "(column-stochastic: sums to 1 over the {v}_next axis)".replace("{v}", v))
       for v in OBS_NAMES},
    "structure": (("seed", "variable"), "final HV parents (= children) over D, HA, BT, TVF; all false "
                  "without HV"),
    "detect_epoch": (("seed",), "the epoch whose detection added the HV; -1 when it never was"),
    "stop_epoch": (("seed",), "the epoch at whose end the seed stopped learning; -1 when it never stopped"),
    "seed": (("seed",), "global seed index of each row"),
    "hv_visits": (("seed", *_OBS_DIMS), "transitions per state x_t in the data of the seed's last fit"),
    # em.hv_card = 3 only (output.stream.CPT_KEYS_K)
    "hv_values": (("seed", *_OBS_DIMS, "HV_value"), "em.hv_card=3 (or em.max_hidden=2) only: final "
                  "P(HV_t = k | D_t, HA_t, BT_t, TVF_t) for k = 1..K-1 (axis HV_value) per seed"),
    "cpt_BT_binary": (("seed", "BT_next", "BT", "SF", "SA", "HV"), "em.hv_card=3 only: the BT table as a binary "
                      "HV (inactive, active) that the claims read: slice 1 mixes the values 1, 2 by their share of "
                      "the fit's data (output.stream.binary_bt); with em.max_hidden=2, HV1's view of the joint "
                      "table (output.stream.first_hv_bt)"),
    # em.max_hidden = 2 only (output.stream.CPT_KEYS_TWO); the cpt_X tables then have 4 joint slots
    # HV = h1 + 2 h2, hv is HV1's P(HV1_t = 1 | ...) and hv_values the joint P(HV = j | ...), j = 1, 2, 3
    "hv2": (("seed", *_OBS_DIMS), "em.max_hidden=2 only: final P(HV2_t = 1 | D_t, HA_t, BT_t, TVF_t) of the second "
            "HV (all 0 without it); the cpt_X tables then hold 4 joint slots HV = h1 + 2 h2 and hv is HV1's"),
    "structure2": (("seed", "variable"), "em.max_hidden=2 only: the second HV's parents (= children) over D, HA, "
                   "BT, TVF; all false without it"),
    "detect2_epoch": (("seed",), "em.max_hidden=2 only: the epoch whose detection added the second HV; -1 when it "
                      "never was"),
}

# summary.json, key by key (nested keys joined by "."). Rates are {rate, lo, hi, k, n} (Wilson 95 %);
# behaviour blocks are {<column>: {mean, sem}, floor_dependent, reached}.
RATE = "a rate {rate, lo, hi, k, n} (Wilson 95 %)"
BEHAVIOUR_BLOCK = ("{<seeds column>: {mean, sem}} over the bumps, steps, fence, step-aside and surprise columns, "
                   "`reached` (a rate) and `floor_dependent` (the names of the floor-dependent means)")
SUMMARY_DOCS: dict[str, str] = {
    "n_seeds": "seeds in the run",
    "detection_rate_epoch0": f"share of seeds with a latent event in epoch 0: {RATE}",
    "detection_rate_any_epoch": f"share of seeds with a latent event in any epoch: {RATE}",
    "hv_added_rate": f"share of seeds whose model ends with the hidden variable: {RATE}",
    "structure_sets": "{SET: rate} over the final HV parents (= children) sets, e.g. `D+BT`; `none`: no HV",
    "related_sets_epoch0": "{SET: rate} over epoch 0's related-variable sets",
    "hv_table_bt_d": "the learned P(HV=1 | BT_t, D_t) over the seeds whose structure is exactly {D, BT}: "
                     "{n_seeds, index, mean, q05, q95} (tables as [bt][d]); {n_seeds: 0} when there is none",
    "bt_marginal_before": "P(BT_t+1 | BT_t) of the initial model, uniform over the 55 actions, as [bt_t][bt_t+1]",
    "bt_marginal_hv1": "the learned P(BT_t+1 | HV=1, BT_t) over the seeds with BT in the structure (same "
                       "layout); null when there is none",
    "bt_marginal_index": "the layout of the two `bt_marginal_*` tables",
    "before": f"behaviour in epoch 0: {BEHAVIOUR_BLOCK}",
    "after": "the same over each seed's final epoch (its convergence epoch stop_epoch, or the last one) "
             "played with the HV, as the claims' *after*; null when there is none",
    "after_n_seeds": "seeds counted in `after`",
    "after_first": "the same over each seed's first epoch with the HV (detect_epoch + 1), as `claims_first`'s "
                   "*after*; null when there is none",
    "with_hv_all_epochs": "the same over every (seed, epoch) played with the HV; null when none",
    "per_epoch": "{epoch: behaviour block} for every epoch (all seeds)",
    "control_no_fence": "the no-fence control (experiment.control=no_fence): `detection_rate` (a rate) and its "
                        "behaviour block; absent without a control",
    "convergence": "{converged_share, not_converged_share, median_epochs, median_epochs_converged, "
                   "max_epochs}: the seeds that converged under experiment.stop (stop_epoch >= 0) and those that "
                   "reached max_epochs without converging, each a rate {rate, lo, hi, k, n} (Wilson 95 %); the "
                   "median epochs played while learning; `stop_selection`: {n, bumps, reached}, over the seeds "
                   "that converged before the last epoch the paired mean difference (Student-t 95 %) replays of "
                   "the final model minus its convergence epoch (null without such seeds)",
    "claims": "SPEC §7's claims 0-7 on the final model: a list of {id, name, verdict (holds | fails | "
              "undetermined), statistic, lo, hi, n, measure, after = final} (acslwl_jax/output/claims.py; "
              "RunResult.claims as a table); empty in a model-world run (see `recovery`)",
    "claims_first": "the same claims scored at the first epoch with the HV (after = first, a transient), "
                    "beside `claims`; empty in a model-world run",
    "claims_last": "the same claims scored at the run's last epoch for every seed (after = last: a converged "
                   "seed's final model replayed on fresh keys, unselected by the stop rule), beside `claims`; "
                   "empty in a model-world run",
    "learning_curve": "{epochs, improved_share}: per epoch {epoch, n, bumps {mean, lo, hi} (Student-t 95 %), "
                      "reached (a rate), still_learning (a rate)}, and the share of seeds (a rate, with its "
                      "`window` of epochs) whose bumps in each of the run's last 3 epochs are below their epoch 0",
}
# Keys another part of the engine may add (read where present; documented here so the page lists them).
SUMMARY_OPTIONAL_DOCS: dict[str, str] = {
    "second_hv": f"em.max_hidden=2: the second HV, {{added_rate: {RATE}, structure_sets: {{SET: rate}} over its "
                 "final parents (= children) sets (`none`: no second HV)}",
    "recovery": "a model-world run (env.kind=model_world): the known truth recovered, records {id (size | "
                "power | related_set | hv_table), name, verdict, statistic, lo, hi, n, measure} "
                "(acslwl_jax/output/recovery.py)",
    "world_truth": "a model-world run: the truth the recovery is scored against {related_set, has_latent, "
                   "children, alpha, hv_support, hv}",
}

# aggregate.parquet (acslwl-aggregate, output/aggregate.py): one row per (job, epoch). NAME and SET
# stand for families of columns; every column of a table matches exactly one pattern.
AGGREGATE_COLUMN_DOCS: dict[str, str] = {
    "job": "the job's directory relative to the aggregated directory (shards of one run: joined by `;`)",
    "study": "experiment.name of the job",
    "<group>.<key>": "one column per configuration key a job overrode or that differs between jobs: the "
                     "job's resolved value (lists as JSON text; null as a missing value)",
    "epoch": "epoch index, 0-based",
    "n_seeds": "seeds of the job",
    "n": "seeds counted in the row's rates",
    "n_active": "seeds still learning at the start of the epoch",
    "n_hv_active": "seeds playing the epoch with the HV",
    "n_shards": "seed-range shards merged into the row (experiment.seed_start); present when a job is sharded",
    "k_NAME": "count of seeds for the rate NAME",
    "rate_NAME": "k_NAME / n; NAME is detected, hv_added, hv_active, reached, reached_before (epoch 0), "
                 "related_SET (the epoch's related-variable set is exactly SET, e.g. related_D+BT, "
                 "related_none) or structure_SET (the seed's final HV parents = children)",
    "rate_NAME_lo": "lower end of the rate's Wilson 95 % interval",
    "rate_NAME_hi": "upper end of the rate's Wilson 95 % interval",
    "NAME_mean": "mean over the epoch's seeds of bumps, steps or right_share",
    "NAME_sem": "its standard error",
    "NAME_mean_before": "the same mean in epoch 0 (before learning)",
    "NAME_sem_before": "its standard error",
    "claim<id>_verdict": "claim <id> (0-7) of the job: holds, fails or undetermined (the same on every row "
                         "of the job; missing for runs without claims)",
    "claim<id>_stat": "the statistic the claim's verdict rests on",
    "claim<id>_lo": "lower end of its 95 % interval",
    "claim<id>_hi": "upper end of its 95 % interval",
    "claim<id>_first_verdict": "the claim's verdict at the first epoch with the HV (`claims_first`), where "
                               "the runs have it",
    "claim<id>_last_verdict": "the claim's verdict at every seed's last epoch (`claims_last`), where the runs "
                              "have it",
    "recovery_<id>_verdict": "a model-world job: the recovery record <id> (size, power, related_set, hv_table) "
                             "holds, fails or is undetermined (summary.json recovery)",
    "recovery_<id>_stat": "its statistic",
    "recovery_<id>_lo": "lower end of its 95 % interval",
    "recovery_<id>_hi": "upper end of its 95 % interval",
    "wall_time_s": "wall time of the job (s; summed over shards)",
    "seed_steps_per_s": "simulated seed-steps per second of phase 2, the first call's compile included",
}


def aggregate_pattern(column: str) -> str | None:
    """The :data:`AGGREGATE_COLUMN_DOCS` entry that an aggregate column belongs to (None: undocumented)."""
    import re

    if column in AGGREGATE_COLUMN_DOCS:
        return column
    rules = [(r"^k_.+$", "k_NAME"), (r"^rate_.+_lo$", "rate_NAME_lo"), (r"^rate_.+_hi$", "rate_NAME_hi"),
             (r"^rate_.+$", "rate_NAME"), (r"^claim\d+_first_verdict$", "claim<id>_first_verdict"),
             (r"^claim\d+_last_verdict$", "claim<id>_last_verdict"),
             (r"^claim\d+_verdict$", "claim<id>_verdict"), (r"^claim\d+_stat$", "claim<id>_stat"),
             (r"^claim\d+_lo$", "claim<id>_lo"), (r"^claim\d+_hi$", "claim<id>_hi"),
             (r"^recovery_[a-z_]+_verdict$", "recovery_<id>_verdict"),
             (r"^recovery_[a-z_]+_stat$", "recovery_<id>_stat"),
             (r"^recovery_[a-z_]+_lo$", "recovery_<id>_lo"), (r"^recovery_[a-z_]+_hi$", "recovery_<id>_hi"),
             (r"^(bumps|steps|right_share)_mean_before$", "NAME_mean_before"),
             (r"^(bumps|steps|right_share)_sem_before$", "NAME_sem_before"),
             (r"^(bumps|steps|right_share)_mean$", "NAME_mean"), (r"^(bumps|steps|right_share)_sem$", "NAME_sem"),
             (r"^[a-z0-9_]+\.[a-z0-9_.]+$", "<group>.<key>")]
    for pattern, name in rules:
        if re.match(pattern, column):
            return name
    return None


class UndescribedColumn(KeyError):
    """A table column without an entry in the data dictionary."""


def describe(table: str, column: str) -> tuple[str, str]:
    """``(description, unit)`` of ``column`` of ``table`` (``"seeds"`` or ``"steps"``).

    Raises:
      UndescribedColumn: the column has no entry (add one to this module).
    """
    try:
        return TABLES[table][column]
    except KeyError:
        raise UndescribedColumn(f"column {column!r} of {table}.parquet has no description in "
                                "acslwl_jax/output/schema.py (add one)") from None


def to_arrow(df, table: str) -> pa.Table:
    """The DataFrame as an arrow table whose schema carries the data dictionary.

    Every field's metadata holds ``description`` and ``unit``; the schema metadata holds
    ``acslwl.schema_version`` (:data:`SCHEMA_VERSION`) and ``acslwl.table``.

    Raises:
      UndescribedColumn: a column of ``df`` is not in the dictionary.
    """
    tbl = pa.Table.from_pandas(df, preserve_index=False)
    fields = []
    for f in tbl.schema:
        desc, unit = describe(table, f.name)
        fields.append(f.with_metadata({b"description": desc.encode(), b"unit": unit.encode()}))
    meta = dict(tbl.schema.metadata or {})
    meta.update({VERSION_KEY: SCHEMA_VERSION.encode(), TABLE_KEY: table.encode()})
    return tbl.cast(pa.schema(fields, metadata=meta))


def read_dictionary(path) -> dict[str, dict[str, str]]:
    """The data dictionary stored in a parquet file: ``{column: {"description", "unit"}}`` plus
    ``{"__schema__": {"version", "table"}}`` (empty strings for a file written without one)."""
    import pyarrow.parquet as pq

    schema = pq.read_schema(path)
    out = {f.name: {k.decode(): v.decode() for k, v in (f.metadata or {}).items()} for f in schema}
    meta = schema.metadata or {}
    out["__schema__"] = {"version": meta.get(VERSION_KEY, b"").decode(),
                         "table": meta.get(TABLE_KEY, b"").decode()}
    return out


def _rows(docs: dict[str, str]) -> list[str]:
    return [f"| `{k}` | {v.replace('|', chr(92) + '|')} |" for k, v in docs.items()]


def markdown_other_files() -> str:
    """``summary.json``'s keys, ``cpts.npz``'s arrays and ``aggregate.parquet``'s columns as markdown."""
    lines = ["## Keys of the other files", "", "### `summary.json`", "",
             "`RunResult.summary` in Python. Nested blocks are described by their layout.", "",
             "| key | content |", "|---|---|", *_rows(SUMMARY_DOCS),
             *_rows({k: v + " (where the engine writes it)" for k, v in SUMMARY_OPTIONAL_DOCS.items()}), "",
             "### `cpts.npz` (and `cpts/part-*.npz`)", "",
             "`RunResult.cpts[name]` is the NumPy array; `RunResult.cpt(name)` the same as an xarray DataArray "
             "with these named axes (coordinates: `seed` the global seed index, `variable` the observation "
             "names, every other axis its category index).", "",
             "| array | axes | content |", "|---|---|---|"]
    for name, (dims, desc) in CPT_DOCS.items():
        lines.append(f"| `{name}` | ({', '.join(dims)}) | {desc.replace('|', chr(92) + '|')} |")
    lines += ["", "### `aggregate.parquet` (`acslwl-aggregate`, `acslwl_jax.aggregate_sweep`)", "",
              "One row per (finished job, epoch). `NAME`, `SET` and `<id>` stand for families of columns.", "",
              "| column | content |", "|---|---|", *_rows(AGGREGATE_COLUMN_DOCS), ""]
    return "\n".join(lines)


def markdown_tables() -> str:
    """The dictionary as markdown tables (one per table), for ``docs/outputs.md``."""
    from acslwl_jax.output import tables  # the written column order

    order = {"seeds": list(tables.SEED_COLUMNS), "steps": list(tables.STEP_COLUMNS)}
    lines = []
    for table, docs in TABLES.items():
        names = [c for c in order[table] if c in docs] + [c for c in docs if c not in order[table]]
        lines += [f"### `{table}.parquet` (schema version {SCHEMA_VERSION})", "",
                  "| column | unit | description |", "|---|---|---|"]
        for name in names:
            desc, unit = docs[name]
            desc = desc.replace("|", "\\|")
            lines.append(f"| `{name}` | {unit} | {desc} |")
        lines.append("")
    return "\n".join(lines)


DOC_HEADER = """# Outputs: the files of a run, and every column

<!-- GENERATED by scripts/gen_output_docs.py from acslwl_jax/output/schema.py; do not edit by hand:
     run `python3 scripts/gen_output_docs.py` (tests/test_output_docs.py checks it). -->

A run directory (`output.dir`, or one job of a sweep) is written whole or not at all, by one owner
(`acslwl_jax/output/store.py`): while a job runs, its files are written into `.staging-<pid>/`, and
moved into place at the end with `DONE` last. A directory holding `DONE` holds exactly one job's
files; a directory without it is unfinished (or failed, with `FAILED`) and is cleaned and re-run by
the next job that uses it. The engine never touches what it did not write: the next job removes only
its staging directories, its temporary files, its `FAILED` and the entries named in `.owned`; a
directory holding anything else (a `figures/` of your own, a link named `.lock`) is refused with one
line naming it, exit status 2, before anything in it is changed. No file is written through a
symbolic link.

| file | what it holds |
|---|---|
| `seeds.parquet` | one row per (seed, epoch); columns below |
| `steps.parquet` | one row per (seed, epoch, step) of the first `output.trace_seeds` seeds; columns below |
| `control.parquet` | no-fence control (`experiment.control=no_fence`): epoch 0 of the same seeds without the fence |
| `summary.json` | cross-seed summary, `claims`, `claims_first`, `claims_last`, `convergence`, `learning_curve` |
| `cpts.npz` | final `hv`, `cpt_D/HA/BT/TVF`, `structure`, `detect_epoch`, `seed`, `hv_visits`, `stop_epoch` |
| `cpts/part-*.npz` | streamed runs (`experiment.chunk_size > 0`): the same arrays, a shard per chunk (`read_cpts`) |
| `run.json` | resolved config, command-line overrides, versions, `git_revision`, `git_dirty`, devices, timings |
| `phase1_edges.parquet`, `phase1.json` | with `agent.initial_ddn=learned`: phase 1's edges and report |
| `figures/*.png` | with `output.figures=true`: `learning_curve.png`, `claims.png`; the traced seeds' paths, surprises |
| `.hydra/` | Hydra's composed `config.yaml`, `hydra.yaml`, `overrides.yaml` of the job |
| `DONE` | JSON: the manifest (size and SHA-256 of every file), the resolved configuration, its hash, the run id |
| `FAILED` | JSON, instead of `DONE`: the error type, message, traceback tail and `reason` (below) |
| `.owned` | JSON: the entries the job moved in (written before them, kept), which a later job may remove |
| `.lock` | the lock file (`fcntl.flock`) of the directory's owner; holds the owner's pid while it runs |
| `acslwl-run.log` | the job's log (Hydra), the summary included |

`control.parquet` has the seeds-table columns, one row per seed with `epoch` 0 (claim 0). In
`cpts.npz`, `hv_visits` [n, 5, 11, 2, 2] counts the transitions per state x_t in each seed's last fit.
`summary.json["claims"]` lists SPEC §7's claims 0-7 scored on the **final** model as `{id, name,
verdict, statistic, lo, hi, n, measure, after}` with `verdict` one of `holds`, `fails`, `undetermined`
and `after` = `"final"` (each seed's convergence epoch `stop_epoch`, or its last epoch when it never
converged); `summary.json["claims_first"]` is the same list scored at the first epoch with the HV
(`detect_epoch + 1`, `after` = `"first"`: a transient, not the result of learning), and
`summary.json["claims_last"]` the same list at the run's last epoch for every seed (`after` = `"last"`:
a converged seed's final model replayed on fresh keys; `convergence["stop_selection"]` measures how far
the convergence epoch is from those replays)
(`acslwl_jax/output/claims.py`). `summary["before"]` is epoch 0, `summary["after"]` each seed's final
epoch (as for the claims), `summary["after_first"]` its first epoch with the HV.
`summary.json["convergence"]` is `{converged_share, not_converged_share, median_epochs,
median_epochs_converged, max_epochs}`, each share `{rate, lo, hi, k, n}` (Wilson 95 %): only seeds that
converged under `experiment.stop` count as converged. `summary.json["learning_curve"]` is `{epochs,
improved_share}`: per epoch `{epoch, n, bumps: {mean, lo, hi}, reached, still_learning}` (Student-t and
Wilson 95 %) and the share of seeds whose bumps in each of the run's last 3 epochs are below their
epoch-0 bumps (`window`: those epochs). A model-world run (`env.kind=model_world`) has
`summary.json["recovery"]` (`size`, `power`, `related_set`, `hv_table`: the known truth recovered,
`acslwl_jax/output/recovery.py`) and `world_truth` instead, with empty `claims` and `claims_first`.

**Resume.** Running a job again on a directory with `DONE` skips it (nothing is touched) when the
resolved configuration has the same hash (the keys under `output.*`, `experiment.chunk_size`,
`experiment.shard` and `experiment.workers` are left out: they change no number) and every file
matches `DONE`'s manifest (sizes, then SHA-256); a different configuration exits with status 2 and
names the differing keys,
a damaged directory (a flipped byte, an edited `run.json`, a deleted file) exits with status 2 and
names the file. A second job on a directory in use exits with status 2 (`output.wait=true` queues
it instead).

**Verified reads.** `acslwl_jax.load_run`, `load_sweep`, `aggregate_sweep` and `acslwl-aggregate`
check every finished directory against its manifest first and refuse a damaged one with one line
naming the file; `verify=False` (`acslwl-aggregate --no-verify`) reads the files unchecked, e.g. the
directories of an older version whose `DONE` has no manifest.

**Failures.** An operating-system error while the job writes (a full disk: `ENOSPC`) is one line and
exit status 2; SIGINT / SIGTERM (Ctrl-C, including during compilation) stops the job at once with
one line and exit status 130 / 143. Either way nothing is committed (no `DONE`), `FAILED` says why
(when the disk has room for it: `reason` is `io`, `interrupted`, or `error` for a job that raised),
and the same command run again starts over.

## Loading results

```python
import json, pathlib
import numpy as np, pandas as pd, pyarrow.parquet as pq

run = pathlib.Path("outputs/default/2026-01-05_10-00-00")   # or your output.dir
assert (run / "DONE").exists()                               # finished, and written whole
seeds = pd.read_parquet(run / "seeds.parquet")               # one row per (seed, epoch)
steps = pd.read_parquet(run / "steps.parquet")               # traced seeds, one row per step
config = json.loads((run / "run.json").read_text())["config"]
cpts = np.load(run / "cpts.npz")                             # cpts["hv"]: (n_seeds, 5, 11, 2, 2)

# The data dictionary travels with each table:
schema = pq.read_schema(run / "seeds.parquet")
print(schema.metadata[b"acslwl.schema_version"])             # b'2'
print(schema.field("bumps").metadata)                        # {b'description': ..., b'unit': b'count'}

# Check a finished directory against its manifest:
from acslwl_jax.output import store
assert store.verify(run) == []

# The same through the public API:
import acslwl_jax as ax
r = ax.load_run(run)                                         # RunResult: seeds, steps, summary, cpts, ...
r.claims                                                     # the claims' verdicts as a DataFrame
r.cpt("hv")                                                  # xarray DataArray (seed, D, HA, BT, TVF)
```

`acslwl_jax.output.schema.read_dictionary(path)` returns the dictionary of a file as a dict. A sweep's
jobs are combined by `acslwl-aggregate DIR` (`docs/sweeps.md`).

## Units

`count`: a number of events; `index`/`step`: a 0-based index; `category`: a discrete value of a
variable (SPEC §1-§2); `bool`: true/false; `1`: a dimensionless ratio or standardised statistic;
`probability`: in [0, 1]; `arena`: arena length units (as `env.width`); `utility`: SPEC §2's utility
scale; `nats`: a natural-log likelihood; `set`: variable names joined by `+`.

## Columns
"""


def render_outputs_doc() -> str:
    """The whole ``docs/outputs.md`` page: the run-directory files, how to load them, the data
    dictionary (:func:`markdown_tables`) and the keys of the other files (:func:`markdown_other_files`)."""
    return DOC_HEADER + "\n" + markdown_tables() + "\n" + markdown_other_files()
