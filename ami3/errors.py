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


class Interrupted(KeyboardInterrupt):
    """A stop asked for by a signal (SIGINT, SIGTERM): cleanup runs as the exception
    unwinds; the CLI prints ``message`` and exits with 128 + the signal's number."""

    def __init__(self, signum: int = 2, message: str = "interrupted") -> None:
        super().__init__(message)
        self.signum, self.message = signum, message

    @property
    def exit_code(self) -> int:
        """The process exit status for this stop: 128 + the signal's number."""
        return 128 + self.signum
def os_error(exc: OSError, path: object, action: str,
             kind: type[Ami3Error] = ProcessingError) -> Ami3Error:
    """One line for an OSError: ``<path>: cannot <action>: <reason>`` (raise it ``from None``).

    kind : ProcessingError for writing (default), InputDataError for reading
    """
    reason = exc.strerror or str(exc) or type(exc).__name__
    where = exc.filename if exc.filename and str(exc.filename) != str(path) else None
    return kind(f"{path}: cannot {action}: {reason}" + (f" ({where})" if where else ""))
