# @package _global_
# A learner that plans three steps ahead, ties what it learns across actions and refits every 25
# steps: trial 71 of the second design-space search (acslwl-search, conf/search/detour.yaml, after
# em.refit_every joined its space; docs/operating-region.md). On its 512 search seeds
# (experiment.seed=0) claims 0, 1, 6 and 7 held on the final model and at every seed's last epoch,
# but its learning curve alternates between two policies from epoch to epoch (bumps 14.8, 7.6, 14.7,
# 7.6, ...), and the run's last epoch (9 of 0-9) is a low one. Confirmed or not on fresh seeds, and
# with an eleventh epoch: docs/operating-region.md.
# Values are the search's, rounded to 3 significant digits; every key differs from SPEC:
#   acslwl-run +variant=detour_refit
agent:
  # The appendix prior's free numbers (SPEC §2), as the search left them.
  p: 0.144  # SPEC 0.2: the HA balance of SA vs SF
  l_left: 0.681  # SPEC 0.5: P(BT'=0 | BT=1) of a left step
  l_straight: 0.746  # SPEC 0.6
  l_right: 0.806  # SPEC 0.65
  c_straight: 0.997  # SPEC 0.99
  c_aside: 0.997  # SPEC 0.95
  d_up: 0.0402  # SPEC 0: D may increase by a bin
  zero_mass: 0.0212  # SPEC 0: prior smoothing of the D and HA zero cells (SPEC §5)
  horizon: 3  # SPEC 1: the policy from 3 finite-horizon backups (SPEC §5, "Planning horizon")
  gamma: 0.561  # SPEC 0.9 (used only with horizon > 1)
utility:
  depth: -1.96  # SPEC -2
  heading: -1.46  # SPEC -1
  tvf: 6.92  # SPEC 10
  bump: -12.8  # SPEC -10
  energy_scale: 0.0605  # SPEC 0.1
surprise:
  test: pooled  # SPEC per_step: the pooled test over the epoch's latent events
  alpha: 0.01  # SPEC 0.05
  detect_threshold: 0.99  # SPEC 1 - alpha/2
em:
  data: epoch  # SPEC cumulative: each fit on its own epoch's data
  kappa: 5.62  # SPEC 1: the MAP blend weighs the prior more
  tying: hierarchical  # SPEC none: per-action columns pulled toward one shared HV effect (SPEC §5)
  tie_l2: 0.0593  # SPEC 1.0
  refit_every: 25  # SPEC 0: refit and rebuild the policy every 25 steps of an epoch with the HV
