"""The one error type for input that cannot be used; the modules' own errors (``BagError``, ...) derive from it."""


class InvalidInput(ValueError):
    """Input from a user, a file or a topic that cannot be used; the message says why."""
