"""Error types shared across controlagent.

Every error a user can cause (a malformed plant, an impossible specification, a bad
controller) is a :class:`ControlAgentError`, so the CLI can print its message and exit
cleanly instead of dumping a traceback.
"""

from __future__ import annotations


class ControlAgentError(ValueError):
    """Base class for errors caused by user input."""


class PlantError(ControlAgentError):
    """A plant description could not be parsed or is not a valid transfer function."""


class ControllerError(ControlAgentError):
    """Controller parameters or coefficients are invalid."""


class RequirementsError(ControlAgentError):
    """A requirement set is contradictory or impossible."""


class EvaluationError(ControlAgentError):
    """A loop the evaluator cannot measure within its limits (numerically or in time)."""


class ModelError(ControlAgentError):
    """A model is unknown, missing, or its file does not match the registry."""
