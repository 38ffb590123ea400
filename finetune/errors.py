"""The fine-tuning kit's error: every refusal of its input is one (``controlagent.finetune.data`` re-exports it)."""

from __future__ import annotations

from controlagent.errors import ControlAgentError


class FinetuneError(ControlAgentError):
    """Bad fine-tuning input: a seed, a trace folder, a recipe or a checkpoint."""
