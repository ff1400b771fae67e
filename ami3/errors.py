"""The one exception family of ami3; the CLI turns these into one-line messages."""


class Ami3Error(Exception):
    """Base class of every error ami3 raises on purpose."""

    exit_code = 1


class ConfigError(Ami3Error):
    """A configuration or usage problem (bad key, type, value); exit status 2."""

    exit_code = 2


class InputDataError(Ami3Error):
    """An input file that cannot be used (wrong mode, truncated, malformed); exit 1."""

    exit_code = 1


class ProcessingError(Ami3Error):
    """A failure while processing valid inputs; exit status 1."""

    exit_code = 1
