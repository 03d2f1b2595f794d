"""User-facing errors: the CLI prints them as one line and exits with code 2."""


class RipError(Exception):
    """Base class for errors caused by bad input (a file, a flag, a request)."""


class CLIError(RipError):
    """A command-line mistake (a flag's value, a missing file): one line, exit code 2."""
