"""Errors meant for the user: the CLI prints their message, without a traceback."""


class ModemUserError(ValueError):
    """A bad input (task name, config value, file) with a message that says how to fix it."""


class SuiteNotInstalledError(ModemUserError):
    """The package behind a benchmark suite is missing."""
