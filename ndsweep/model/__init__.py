"""The model layer: groups, carts and units, effects, torque inputs, geometry, forces and
equations of motion, equilibrium, energies and the static rigid model (docs/model.md).
Nothing here integrates or writes files.

The public names are re-exported by `ndsweep`. Loading this layer configures JAX and
equinox first (`ndsweep.configure`'s defaults, unless it was called already); it imports
none of its modules itself, so loading one of them does not load the rest."""

from ..config import ensure_configured

ensure_configured()
