# @package _global_
# MapBounds clips a move at the arena wall instead of skipping it (env.map_bounds: skip -> clip).
# Differs from SPEC §1 only in env.map_bounds. Defensible: the appendix says an action that would
# take the agent out of the arena "will not be carried out", which SPEC reads as "skip the whole
# component"; stopping at the wall is the other common reading of a bounds restrictor (gym-style
# clipping), and with skip an agent whose next full forward step would cross x = 10 stands still
# for the rest of the epoch (docs/reproduction.md, "MapBounds").
#   acslwl-run +variant=clip
env:
  map_bounds: clip
