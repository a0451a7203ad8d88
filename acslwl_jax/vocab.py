"""The vocabulary of the model: variable names and cardinalities (SPEC §1-§2), defined once, no JAX.

Observation variables are ordered (D, HA, BT, TVF) everywhere (tables, masks, CPT tuples, columns);
decisions are (SF, SA), a joint action has the flat index ``sf * N_SA + sa``.
"""

OBS_NAMES = ("D", "HA", "BT", "TVF")  # depth, heading angle, barrier tactile, target in visual field
N_D, N_HA, N_BT, N_TVF = 5, 11, 2, 2
OBS_CARDS = (N_D, N_HA, N_BT, N_TVF)
N_STATES = N_D * N_HA * N_BT * N_TVF  # 220 observation states
ACTION_NAMES = ("SF", "SA")  # Step Forward, Step Aside
N_SF, N_SA = 5, 11
N_ACTIONS = N_SF * N_SA  # 55 joint actions
N_HV = 2  # the hidden variable is binary
HA_CENTRE = 5  # the HA bin holding angle 0 (and the SA category of no sideways move)
SA_STRAIGHT = 5  # the Step Aside category of no sideways move: SA > 5 moves right (toward -y)
