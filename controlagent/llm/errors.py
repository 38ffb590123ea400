"""Errors raised by the LLM layer.

A chat call reports everything the *model* does wrong (a truncated answer, invalid JSON,
a schema violation) inside its :class:`~controlagent.llm.base.ChatResult`. Exceptions are
kept for problems a caller or user must fix: a bad schema, a backend that gave no answer
at all, a missing or corrupted model file (:class:`controlagent.catalog.models.ModelError`), a malformed
config file (:class:`controlagent.catalog.config.ConfigError`).
"""

from __future__ import annotations

from controlagent.errors import ControlAgentError


class LLMError(ControlAgentError):
    """Base class of the errors raised by :mod:`controlagent.llm`."""


class SchemaError(LLMError):
    """A JSON schema uses keywords outside the supported subset."""


class BackendError(LLMError):
    """A backend could not produce an answer (unreachable, refused, misconfigured)."""
