"""Type aliases of ndsweep's signatures (jaxtyping: dtype and shape in the annotation).

Functions of one design are written unbatched; under `jax.vmap` every array gains a
leading batch axis.
"""

from __future__ import annotations

from typing import TypeAlias

import numpy as np
from jaxtyping import Array, Bool, Float

#: A real scalar: a Python float or a 0-d array (non-dimensional unless the name says).
Scalar: TypeAlias = Float[Array, ""] | float
#: A real scalar computed by JAX.
ScalarArray: TypeAlias = Float[Array, ""]
#: Generalized coordinates q = (theta, c).
Coords: TypeAlias = Float[Array, "2"]
#: A 2-vector: a point (x, y), or generalized forces or accelerations on (theta, c).
Vec2: TypeAlias = Float[Array, "2"]
#: The state y = (theta, c, theta_dot, c_dot).
State: TypeAlias = Float[Array, "4"]
#: Floor contact on (True) or off.
Contact: TypeAlias = Bool[Array, ""] | bool
#: A batch of real values, one per design.
Batch: TypeAlias = Float[Array, " n"] | np.ndarray
