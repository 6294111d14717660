"""The one exception type for mistakes a user can make (bad files, impossible carts)."""


class UserError(ValueError):
    """A problem with the user's input. The CLI prints its message on one line and exits 2."""


def is_positive_int(value: object) -> bool:
    """Whether `value` is an int of at least 1 (a bool is not a count)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


class NdsweepWarning(UserWarning):
    """Something the user should know that does not stop the run (a doubtful design, a
    damaged saved chunk computed again). The CLI prints it as one line,
    `ndsweep: warning: ...`."""
