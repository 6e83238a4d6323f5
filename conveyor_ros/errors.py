"""The root of every error this package raises for a person to read: a one-line message that
names what was wrong and what is allowed (a parameter, a file, a drive, a record). Each layer
derives its own (`config.ParameterError`, `backend.BackendError`, the twin's `FitError`, ...),
as python-can's exceptions derive from ``can.CanError``; a command-line tool catches this one
type to print ``error: <message>``. No imports: every layer may use it.
"""


class ConveyorError(Exception):
    """An error meant for the operator: its message is the whole story, in one line."""
