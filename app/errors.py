"""Errors the command line reports as one clear line and a non-zero exit code."""


class UserError(Exception):
    """Bad input or usage: the message names the file, topic, field or flag."""


class LogError(UserError):
    """A log that cannot be read: the message names the file, topic and message index."""
