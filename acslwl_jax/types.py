"""Array aliases and shape conventions.

Shapes are written in comments as ``float[n_seeds, t_max, 4]``. Axis order conventions:

* observation variables in the order (D, HA, BT, TVF), cardinalities (5, 11, 2, 2);
* joint actions as (SF, SA) categories, cardinalities (5, 11), flat index ``sf * 11 + sa``;
* CPT tensors ``T_X[x_next, x_prev, sf, sa, h]`` (column-stochastic: axis 0 sums to 1);
* a leading seed axis on everything that comes out of a batch.
"""

from typing import Any

import jax

Array = jax.Array
PRNGKey = jax.Array
PyTree = Any
