"""User-facing errors: one clear line, no traceback."""


class UserError(Exception):
    """A mistake in the user's input (file, argument, parameter). Printed as one line, exit code 2."""
