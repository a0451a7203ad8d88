# @package _global_
# The HA transition of the prior weighs Step Aside more (agent.p: 0.2 -> 0.8).
# Differs from SPEC §2 (and from the paper's prior) only in agent.p. Defensible as a sensitivity
# check, not as the paper's agent: the appendix introduces p "to balance the importance of SA and
# SF" and fixes p = 0.2 "after testing that the agent behaved correctly"; with p = 0.2 the prior's
# MEU action never steps aside when BT_t = 0 (energy cost > predicted HA gain in all 110 states),
# so an agent that has passed below the fence cannot climb back to the target's height
# (docs/reproduction.md, claim 7). With p = 0.8 a side step toward the target pays.
#   acslwl-run +variant=sidestep
agent:
  p: 0.8
