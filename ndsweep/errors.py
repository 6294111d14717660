"""The one exception type for mistakes a user can make (bad files, impossible carts)."""


class UserError(ValueError):
    """A problem with the user's input. The CLI prints its message on one line and exits 2."""
