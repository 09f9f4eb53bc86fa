"""Sub-commands of the ``peng-geo`` CLI, one module each with ``register(subparsers)``."""
