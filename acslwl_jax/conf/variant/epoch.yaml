# @package _global_
# EM on the last epoch's transitions only (em.data: cumulative -> epoch), the engine's pre-SPEC-§6
# revision default. Refitting from the prior on one epoch makes the CPTs a memoryless function of
# that epoch: the agent alternates between two models (SPEC §6, measured bumps 14.8, 7.6, 14.7, ...).
em:
  data: epoch
