"""The ``controlagent`` command line (:mod:`controlagent.cli.app.app` holds the entry point)."""
