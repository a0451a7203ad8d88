# @package _global_
# The best confirmed learner of the second design-space search (issue #25): today +variant=detour_tied
# (trial 5 of acslwl-search, conf/search/detour.yaml; every key and its SPEC value is commented in
# conf/variant/detour_tied.yaml). On 4,096 seeds the search never used (experiment.seed=1) claims 6
# and 7 hold on the final model and at every seed's last epoch (docs/operating-region.md). Read how:
# its five-step planner detours before any learning (epoch 0), a hidden variable is added on a
# minority of the seeds and relates {TVF} or {D}, never {BT, D}; the learning shaves bumps off the
# detour. It is not an agent that learns the fence and then detours because of it: no configuration
# found does that. The first search's best, +variant=detour before this round, is +variant=detour_tpe.
#   acslwl-run +variant=detour
defaults:
  - detour_tied
  - _self_
