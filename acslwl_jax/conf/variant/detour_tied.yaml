# @package _global_
# A learner that plans five steps ahead and ties what it learns across actions: trial 5 of the
# second design-space search (acslwl-search, conf/search/detour.yaml: NSGA-II over the final-model
# claims; docs/operating-region.md). On its 512 search seeds (experiment.seed=0) claims 0, 6 and 7
# held on the final model and at every seed's last epoch (claims_last); claim 1 (detection in epoch
# 0) did not. Confirmed or not on 4,096 fresh seeds (experiment.seed=1): docs/operating-region.md.
# Values are the search's, rounded to 3 significant digits; every key differs from SPEC:
#   acslwl-run +variant=detour_tied
agent:
  # The appendix prior's free numbers (SPEC §2), as the search left them.
  p: 0.339  # SPEC 0.2: a side step toward the target pays more often
  l_left: 0.323  # SPEC 0.5: P(BT'=0 | BT=1) of a left step
  l_straight: 0.721  # SPEC 0.6
  l_right: 0.809  # SPEC 0.65: a right step from touching is thought to leave the fence
  c_straight: 0.993  # SPEC 0.99
  c_aside: 0.980  # SPEC 0.95
  d_up: 0.0204  # SPEC 0: D may increase by a bin
  zero_mass: 0.0161  # SPEC 0: prior smoothing of the D and HA zero cells (SPEC §5)
  horizon: 5  # SPEC 1: the policy from 5 finite-horizon backups (SPEC §5, "Planning horizon")
  gamma: 0.510  # SPEC 0.9 (used only with horizon > 1)
utility:
  depth: -2.74  # SPEC -2
  heading: -0.871  # SPEC -1
  tvf: 14.6  # SPEC 10
  bump: -8.26  # SPEC -10
  energy_scale: 0.0238  # SPEC 0.1
surprise:
  alpha: 0.01  # SPEC 0.05: a stricter per-step test
  detect_threshold: 0.99  # SPEC 1 - alpha/2
em:
  data: epoch  # SPEC cumulative: each fit on its own epoch's data
  kappa: 0.171  # SPEC 1: the MAP blend trusts the data more
  tying: hierarchical  # SPEC none: per-action columns pulled toward one shared HV effect (SPEC §5)
  tie_l2: 1.58  # SPEC 1.0
