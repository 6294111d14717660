"""Default values that the command line shows before anything heavy is imported (the
engine's settings take theirs from here, so there is one source). No JAX."""

#: The default simulated time of a step input, non-dimensional (3 s on the paper's cart).
DEFAULT_HORIZON = 13.6

#: The default tolerance of a threshold search, relative to the rigid static torque.
DEFAULT_TOL = 1e-4

#: The default relative tolerance of the adaptive step.
DEFAULT_RTOL = 1e-7
