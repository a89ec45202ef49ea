"""Subcommands of the ``hndr`` CLI, one module per group."""
