# @package _global_
# +variant=detour until the second search (issue #25; +variant=detour now names its confirmed learner).
# The best configuration of the first design-space search (+sweep=detour_search then, now
# acslwl-search search=detour_tpe; trial fdee713b07213f5f,
# docs/operating-region.md): detection, the learned BT marginal, the surprise drop, fewer bumps and
# the target reached before and after hold on its 512 search seeds (claims 1, 4, 5, 6, 7); the
# no-fence specificity (0) and the {BT, D} structure (2, hence 3) do not. Those verdicts were
# scored at the first epoch with the HV. On the final model (SPEC §7 revised) it holds claims 1 and
# 6 only, on 1,024 fresh seeds: `acslwl-run +variant=detour_tpe experiment.seed=1 experiment.n_seeds=1024`
# (claim 7 falls to 0.319 [0.292, 0.349]: it does not learn to detour). The second search's
# confirmed learner is +variant=detour_tied (docs/operating-region.md).
# Values are the search's (rounded to 3 significant digits); every key differs from SPEC:
#   acslwl-run +variant=detour_tpe
agent:
  # HA balance of SA vs SF. SPEC 0.2 never makes a left step pay (SPEC §8), so an agent past the
  # fence's end cannot climb back to the target; with 0.45 a side step toward the target pays.
  p: 0.449  # SPEC 0.2
  # L = P(BT'=0 | BT=1) per Step Aside direction. The appendix's 0.5 / 0.6 / 0.65 are chosen, not
  # measured; here a left step from touching is thought to keep touching, a right one to leave it
  # (the fence's open end is to the right, toward -y).
  l_left: 0.307  # SPEC 0.5
  l_straight: 0.430  # SPEC 0.6
  l_right: 0.833  # SPEC 0.65
  # C = P(BT'=0 | BT=0): a touch out of nowhere is rarer than the appendix's 1 - C.
  c_straight: 0.999  # SPEC 0.99
  c_aside: 0.972  # SPEC 0.95
  # D may increase by a bin (the appendix gives it probability 0, so every increase is "impossible").
  d_up: 0.0208  # SPEC 0
utility:
  # The utility's weights are the designer's, not measured; the search kept their signs and order.
  depth: -2.68  # SPEC -2
  heading: -1.32  # SPEC -1
  tvf: 6.70  # SPEC 10
  bump: -7.45  # SPEC -10
  energy_scale: 0.169  # SPEC 0.1
surprise:
  alpha: 0.01  # SPEC 0.05: a stricter per-step test of the observation variables
  detect_threshold: 0.99  # SPEC 1 - alpha/2 = 0.995 at this alpha: |C_U| >= 2.33 marks a latent event
em:
  data: posterior  # SPEC cumulative: the previous fit's counts join the next fit's prior (SPEC §6 variant)
  kappa: 4.83  # SPEC 1: the prior weighs more against the (few) data of a cell
