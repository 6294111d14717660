"""The model layer: groups, carts and units, effects, torque inputs, geometry, forces and
equations of motion, equilibrium, energies and the static rigid model (docs/model.md).
Nothing here integrates or writes files.

The public names are re-exported by `ndsweep`; this package imports nothing itself, so
that loading one module of it does not load the rest."""
