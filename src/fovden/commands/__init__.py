"""One module per ``fovden`` subcommand (see :mod:`fovden.cli` for the protocol)."""
