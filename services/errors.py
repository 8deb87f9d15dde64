"""Errors every room raises for bad input. The CLI prints them as one line, no traceback."""


class EcopilotError(Exception):
    """Base of all errors ecopilot reports to a user."""


class InputError(EcopilotError, ValueError):
    """Bad input: the message names the field (or file, line, column) and the offending value."""
