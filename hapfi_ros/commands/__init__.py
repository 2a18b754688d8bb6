"""Sub-commands of the ``hapfi`` command; each module has ``register(subparsers)``."""
