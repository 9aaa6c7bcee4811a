"""Errors that reach a person.

A :class:`UserError` carries one line that names the file, the problem and what to do. The
command lines print it as ``error: <line>`` and exit non-zero, without a traceback.
"""


class UserError(Exception):
    """A problem with the user's input or environment, reported as one plain line."""


class DatasetError(UserError):
    """A dataset on disk is missing, truncated, corrupt or of an unknown schema version."""
