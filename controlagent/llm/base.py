"""The one chat interface every backend implements, and the result it returns.

A backend subclasses :class:`ChatBackend` and implements only :meth:`ChatBackend._complete`
(turn a :class:`ChatRequest` into raw text plus token counts). Everything else a caller
relies on happens once, here: argument checks, defaults, timing, JSON parsing, schema
validation and tracing. So every backend reports a truncated or malformed answer the
same way: inside the :class:`ChatResult`, never as an exception.
"""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, TypedDict

from controlagent.catalog.limits import MAX_ANSWER_TOKENS
from controlagent.llm.errors import LLMError
from controlagent.llm.schema import JsonSchema, check_schema, parse_answer, validate

logger = logging.getLogger("controlagent.llm")

ROLES = ("system", "user", "assistant")
FINISH_REASONS = ("stop", "length", "error")


class Message(TypedDict):
    """One chat turn: ``{"role": "system" | "user" | "assistant", "content": str}``."""

    role: str
    content: str


@dataclass(frozen=True)
class ChatDefaults:
    """Sampling settings used when a :meth:`ChatBackend.chat` call leaves them out."""

    temperature: float = 0.2
    seed: int = 0
    max_tokens: int = 512


@dataclass(frozen=True)
class ChatRequest:
    """A fully specified chat call, as handed to a backend's :meth:`ChatBackend._complete`."""

    messages: tuple[Message, ...]
    schema: JsonSchema | None
    temperature: float
    seed: int
    max_tokens: int


@dataclass(frozen=True)
class Completion:
    """What a backend produced before parsing: raw text, why it stopped, token counts."""

    text: str
    finish_reason: str
    prompt_tokens: int
    completion_tokens: int
    model: str
    error: str | None = None
    cached_tokens: int = 0


@dataclass(frozen=True)
class ChatResult:
    """The answer to one chat call.

    Attributes
    ----------
    text
        The raw answer text.
    parsed
        The parsed JSON when a schema was given and the answer is valid JSON, else None.
    finish_reason
        ``"stop"`` (the model ended its answer), ``"length"`` (cut at max_tokens) or
        ``"error"`` (the backend answered, but with nothing usable).
    prompt_tokens, completion_tokens
        Token counts as the backend reports them.
    wall_s
        Seconds the call took, end to end.
    model
        Id of the model that answered.
    error
        Why the answer is unusable (truncated, invalid JSON, schema violations), or None.
    cached_tokens
        Prompt tokens served from the backend's prompt cache instead of evaluated.
    """

    text: str
    parsed: Any
    finish_reason: str
    prompt_tokens: int
    completion_tokens: int
    wall_s: float
    model: str
    error: str | None = None
    cached_tokens: int = 0

    @property
    def ok(self) -> bool:
        """True when the model finished normally and the answer passed every check."""
        return self.finish_reason == "stop" and self.error is None


@dataclass(frozen=True)
class TraceRecord:
    """One chat call as written to a trace: the request, the result, the backend."""

    backend: str
    request: ChatRequest
    result: ChatResult
    started_at: float = field(default_factory=time.time)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of the record."""
        return asdict(self)


TraceSink = Callable[[TraceRecord], None]


class ChatBackend(ABC):
    """A chat model behind one call: :meth:`chat`.

    Parameters
    ----------
    defaults
        Temperature, seed and max_tokens used when a call omits them.
    trace
        Called with a :class:`TraceRecord` after every call, e.g. a
        :class:`controlagent.llm.trace.JsonlTrace`.
    """

    name: str = "backend"

    def __init__(self, *, defaults: ChatDefaults | None = None, trace: TraceSink | None = None) -> None:
        self.defaults = defaults or ChatDefaults()
        self.trace = trace

    @property
    @abstractmethod
    def model_id(self) -> str:
        """Id of the model this backend talks to."""

    @abstractmethod
    def _complete(self, request: ChatRequest) -> Completion:
        """Produce the raw completion for `request`; raise BackendError if there is none."""

    def close(self) -> None:
        """Release resources held by the backend (nothing by default)."""

    def chat(
        self,
        messages: Sequence[Mapping[str, Any]],
        *,
        schema: JsonSchema | None = None,
        temperature: float | None = None,
        seed: int | None = None,
        max_tokens: int | None = None,
    ) -> ChatResult:
        """Ask the model and return its answer, parsed and validated when `schema` is given.

        Parameters
        ----------
        messages
            Chat turns, each ``{"role": ..., "content": ...}``.
        schema
            JSON schema (supported subset, see :mod:`controlagent.llm.schema`) that the
            answer must satisfy; backends that can constrain decoding to it do so.
        temperature, seed, max_tokens
            Sampling settings; None takes the backend's :class:`ChatDefaults`.

        Returns
        -------
        ChatResult
            Always returned for any answer the model gave, however broken; check
            :attr:`ChatResult.ok`.

        Raises
        ------
        LLMError
            For invalid arguments or an unsupported schema.
        BackendError
            When the backend produced no answer at all (unreachable, refused).
        """
        request = self._request(messages, schema, temperature, seed, max_tokens)
        started_at = time.time()
        start = time.perf_counter()
        completion = self._complete(request)
        result = _finish(completion, request.schema, time.perf_counter() - start, request.max_tokens)
        logger.debug(
            "%s %s: finish=%s prompt=%d completion=%d %.3fs%s",
            self.name,
            result.model,
            result.finish_reason,
            result.prompt_tokens,
            result.completion_tokens,
            result.wall_s,
            f" error={result.error}" if result.error else "",
        )
        if self.trace is not None:
            self.trace(TraceRecord(self.name, request, result, started_at))
        return result

    def _request(
        self,
        messages: Sequence[Mapping[str, Any]],
        schema: JsonSchema | None,
        temperature: float | None,
        seed: int | None,
        max_tokens: int | None,
    ) -> ChatRequest:
        """Check the arguments of :meth:`chat` and fill in the defaults."""
        turns = tuple(_message(m, i) for i, m in enumerate(messages))
        if not turns:
            raise LLMError("chat() needs at least one message")
        if schema is not None:
            check_schema(schema)
        temperature = self.defaults.temperature if temperature is None else temperature
        seed = self.defaults.seed if seed is None else seed
        max_tokens = self.defaults.max_tokens if max_tokens is None else max_tokens
        check_sampling(temperature, seed, max_tokens)
        return ChatRequest(turns, schema, float(temperature), int(seed), int(max_tokens))


def check_sampling(temperature: float | None = None, seed: int | None = None, max_tokens: int | None = None) -> None:
    """Refuse sampling settings out of range (None: not given); raises :class:`LLMError`."""
    if temperature is not None and not (isinstance(temperature, (int, float)) and 0.0 <= temperature <= 5.0):
        raise LLMError(f"temperature must be a number within [0, 5], got {temperature}")
    if seed is not None and not 0 <= seed < 2**32 - 1:
        raise LLMError(f"seed must be within [0, 2**32 - 2], got {seed}")
    if max_tokens is not None and not 1 <= max_tokens <= MAX_ANSWER_TOKENS:
        raise LLMError(f"max_tokens must be within [1, {MAX_ANSWER_TOKENS}], got {max_tokens}")


def _message(message: Mapping[str, Any], index: int) -> Message:
    """Check one chat turn and return it as a plain :class:`Message`."""
    role, content = message.get("role"), message.get("content")
    if role not in ROLES:
        raise LLMError(f"message {index}: role must be one of {ROLES}, got {role!r}")
    if not isinstance(content, str):
        raise LLMError(f"message {index}: content must be a string, got {type(content).__name__}")
    return Message(role=role, content=content)


def _finish(completion: Completion, schema: JsonSchema | None, wall_s: float, max_tokens: int) -> ChatResult:
    """Parse and validate a raw completion into the :class:`ChatResult` callers see."""
    finish = completion.finish_reason if completion.finish_reason in FINISH_REASONS else "error"
    problems = [completion.error] if completion.error else []
    if finish == "length":
        problems.append(f"answer truncated at max_tokens={max_tokens}")
    parsed = None
    if schema is not None and finish != "error":
        value, parse_error = parse_answer(completion.text)
        if parse_error is not None:
            problems.append(parse_error)
        else:
            violations = validate(value, schema)
            if violations:
                problems.append("schema violation: " + "; ".join(violations))
            else:
                parsed = value
    return ChatResult(
        text=completion.text,
        parsed=parsed,
        finish_reason=finish,
        prompt_tokens=completion.prompt_tokens,
        completion_tokens=completion.completion_tokens,
        wall_s=wall_s,
        model=completion.model,
        error="; ".join(problems) or None,
        cached_tokens=completion.cached_tokens,
    )
