"""Errors that a user can act on.

Code raises `BivoError` with a one-line message naming the file, field or value at fault;
the `bivo` command prints it without a traceback and exits non-zero.
"""


class BivoError(Exception):
    """A problem with the user's input or environment, explained in one line."""
