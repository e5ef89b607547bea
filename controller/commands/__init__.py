"""One module per `cablebot` sub-command; each has ``register(subparsers, common)``. Besides them,
``progress``: the progress line on stderr that the long commands (run, study, bench) share."""
