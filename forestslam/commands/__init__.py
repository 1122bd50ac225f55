"""Subcommands of the `forest-slam` CLI, one module each."""
