# @package _global_
# Detection and behaviour vs the fence's extent, its spike gap and the agent's size.
# The fence and the agent (SPEC §1). Every combination of the grid is a valid detour world
# (tests/test_sweeps.py checks each one against the validator and these rules):
#   * the barrier stays vertical at x = 4.5 up to env.barrier_end = [4.5, 15] (the top wall), so
#     only the y of env.barrier_start varies (a different x would not be axis-aligned);
#   * the barrier's lower end lies below the start (y = 7.5): the fence blocks the straight path;
#   * y_start - agent_side / 2 > 0: the gap below the barrier lets the agent's square through;
#   * agent_side > spike_gap: the agent's square cannot slip between two spikes.
#   acslwl-run -m +sweep=geometry                   # 3 x 2 x 3 = 18 jobs of 1,024 seeds
# The number of spikes (a static shape) changes with barrier_start and spike_gap: each job compiles.
experiment:
  name: geometry
  n_seeds: 1024
hydra:
  sweeper:
    params:
      env.barrier_start: "[4.5,1.5],[4.5,3.0],[4.5,4.5]"
      env.spike_gap: 0.25,0.5
      env.agent_side: 0.6,0.75,1.0
