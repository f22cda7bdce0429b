"""The one exception type users see.

Everything that is the user's fault (a malformed file, too few views, degenerate geometry, a model
name that is not built) raises :class:`InputError` with a message that names the file, the field
or the view and says what to do. The CLI turns it into one line on stderr and exit status 2.
"""


class InputError(ValueError):
    """Bad input: the message says what is wrong and what to do."""


class NotBuiltError(InputError):
    """A model, preset or command whose implementation does not exist yet (exit status 2)."""


class DegenerateError(InputError):
    """The data cannot determine the requested quantity (e.g. all boards parallel)."""
