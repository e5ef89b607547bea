"""One module per `cablebot` sub-command; each has ``register(subparsers, common)``."""
