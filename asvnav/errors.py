"""Exceptions shared across asvnav."""


class UserError(Exception):
    """An error caused by the user's input; the CLI prints it as one line, no traceback, and
    exits with `exit_code`."""

    exit_code: int = 2
