# @package _global_
# The best configuration of the design-space search (+sweep=detour_search, docs/operating-region.md):
# the agent learns to detour (fewer bumps after learning, the target reached before and after).
# Differs from SPEC §2 only in agent.p; confirmed on 4,096 fresh seeds (experiment.seed=1) by
# scripts/operating_region.py, where the claims it holds and those it does not are listed.
#   acslwl-run +variant=detour
agent:
  # The appendix introduces p "to balance the importance of SA and SF" and fixes it at 0.2 "after
  # testing"; with 0.2 the MEU action never steps left (+y) in any state (SPEC §8), so an agent past
  # the fence's end cannot climb back to the target. 0.65 is the search's best value: a side step's
  # predicted heading gain then exceeds its energy and touch costs. The price: HA, not D, is related.
  p: 0.65  # SPEC 0.2: side steps toward the target pay (the search's best; see the header)
