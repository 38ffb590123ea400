"""The two experiments a design runs in, one :class:`Protocol` value each (``docs/protocols.md``).

``paper``: the model writes every number and Python only measures; ``assisted``:
Python's design table is in every prompt. Every module asks the value what differs
between them (prompt folder, table, adapter, teacher, reference methods, the paper's
rows) instead of comparing names. A run without any prompt (``pidtune``) is in
neither: it records :data:`NO_LLM`.

>>> get("paper").shows_table, get("assisted").teacher
(False, 'expert')
"""

from __future__ import annotations

from dataclasses import dataclass

from controlagent.errors import ControlAgentError


@dataclass(frozen=True)
class Protocol:
    """What one protocol changes: the prompts, the adapter, the teacher and the comparisons."""

    name: str
    #: The prompt folder of its compact chat with Python's knobs (None: the shared ``compact/`` one).
    prompt_folder: str | None
    #: Whether the prompt carries Python's design table.
    shows_table: bool
    #: The model-registry field naming its shipped adapter.
    adapter_key: str
    #: The rule that writes its training traces when no teacher is named.
    teacher: str
    #: The rule methods a fine-tuned model is compared against in it.
    reference_methods: tuple[str, ...]
    #: Whether the paper's reference numbers (GPT-4o & co.) apply to its runs.
    paper_rows: bool
    #: Whether an answer whose written steps fail a check (wrong arithmetic, a bracket the memory
    #: contradicts, a knob outside its bound) is asked again: there the model works the knobs out.
    checks_steps: bool


PAPER = Protocol("paper", prompt_folder="paper/", shows_table=False, adapter_key="paper_adapter",
                 teacher="stepwise", reference_methods=("expert", "stepwise", "hand-rule", "pidtune"), paper_rows=True,
                 checks_steps=True)
ASSISTED = Protocol("assisted", prompt_folder=None, shows_table=True, adapter_key="default_adapter",
                    teacher="expert", reference_methods=("expert", "pidtune"), paper_rows=False,
                    checks_steps=False)

#: Every protocol by name, ``paper`` first.
BY_NAME: dict[str, Protocol] = {p.name: p for p in (PAPER, ASSISTED)}
#: Their names, as the public ``controlagent.PROTOCOLS`` lists them.
NAMES: tuple[str, ...] = tuple(BY_NAME)
#: The protocol of a design, run or row that names none (and of those written before protocols existed).
DEFAULT: Protocol = ASSISTED
#: The protocol a run without a language model records: it sends no prompt, so neither applies.
NO_LLM = "none"


def check_protocol(name: str) -> str:
    """``name`` when it is a protocol, else a :class:`ControlAgentError` naming both.

    >>> check_protocol("compact")
    Traceback (most recent call last):
    ...
    controlagent.errors.ControlAgentError: unknown protocol 'compact': protocol must be one of 'paper', 'assisted'
    """
    if name not in BY_NAME:
        raise ControlAgentError(f"unknown protocol {name!r}: protocol must be one of {', '.join(map(repr, NAMES))}")
    return name


def get(name: str) -> Protocol:
    """The protocol called ``name`` (refused like :func:`check_protocol` when there is none)."""
    return BY_NAME[check_protocol(name)]


def paper_rows_apply(name: str) -> bool:
    """Whether the paper's reference rows stand beside a run recorded in protocol ``name``.

    >>> paper_rows_apply("paper"), paper_rows_apply("assisted"), paper_rows_apply(NO_LLM), paper_rows_apply("mixed")
    (True, False, False, False)
    """
    found = BY_NAME.get(name)
    return found is not None and found.paper_rows
