"""Sub-commands of the ``umeda`` command line, one module per group."""
