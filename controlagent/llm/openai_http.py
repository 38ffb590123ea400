"""OpenAI-compatible HTTP chat backend (stdlib ``http.client``), for llama.cpp servers and others.

The API key is read from the environment variable *named* in the config at each request
and is never stored on the backend, so it cannot appear in a repr, a trace, a log line
or an exception message; any server text quoted in an error has it masked as well.

Structured answers: servers differ in how they take a JSON schema. ``response_format``
selects one of

* ``json_schema``: ``{"type": "json_schema", "json_schema": {...}}`` (OpenAI, llama-server);
* ``json_object``: ``{"type": "json_object", "schema": ...}`` (llama_cpp.server);
* ``grammar``: our bounded GBNF in the ``grammar`` field (llama.cpp servers only);
* ``none``: no constraint, the schema is only used to validate;
* ``auto``: try ``json_schema``, then ``json_object``, then ``none`` while the server
  rejects the request's shape, and remember what it accepted.

Whatever the server was asked, the answer is parsed and validated here.
"""

from __future__ import annotations

import http.client
import json
import logging
import math
import os
import socket
import ssl
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from controlagent.catalog.config import ConfigError
from controlagent.catalog.limits import MAX_ANSWER_CHARS, MAX_REPLY_BYTES, MAX_TOKENS_REPORTED
from controlagent.llm.base import ChatBackend, ChatDefaults, ChatRequest, Completion, TraceSink
from controlagent.llm.errors import BackendError
from controlagent.llm.grammar import schema_to_gbnf
from controlagent.catalog.redact import redact_url

logger = logging.getLogger("controlagent.llm.http")

RETRY_STATUSES = frozenset({408, 429, 500, 502, 503, 504})
FALLBACK_STATUSES = frozenset({400, 422})
AUTO_FORMATS = ("json_schema", "json_object", "none")
FORMATS = ("auto", "json_schema", "json_object", "grammar", "none")
MASK = "[redacted]"


@dataclass(frozen=True)
class _HttpFailure:
    """A request that got an HTTP error status; message already redacted."""

    status: int
    message: str

    @property
    def refused_format(self) -> bool:
        """Whether the server rejected the request's shape, e.g. an unknown response_format.

        OpenAI-style servers answer 400 or 422; llama_cpp.server answers 500 with the
        validation error naming ``response_format``.
        """
        return self.status in FALLBACK_STATUSES or "response_format" in self.message


class OpenAIHttpBackend(ChatBackend):
    """Chat through an OpenAI-compatible ``/chat/completions`` endpoint.

    Parameters
    ----------
    base_url
        API root including the version, e.g. ``http://127.0.0.1:8080/v1``.
    model
        Model name sent to the server; None leaves it to the server.
    api_key_env
        Name of the environment variable holding the API key; None sends no key.
    timeout_s
        Total deadline of each HTTP attempt (connect, send, every byte of the reply).
    retries
        Extra attempts after a 408/429/5xx reply, a timeout or a connection error.
    backoff_s, max_backoff_s
        First retry delay, doubled each retry, capped (a ``Retry-After`` header counts
        too, within the cap).
    response_format
        How to ask for JSON, see the module docstring.
    defaults, trace
        See :class:`~controlagent.llm.base.ChatBackend`.
    sleep
        The sleep function used between retries (tests pass a fake).
    """

    name = "openai"

    def __init__(
        self,
        base_url: str,
        model: str | None = None,
        *,
        api_key_env: str | None = None,
        timeout_s: float = 120.0,
        retries: int = 3,
        backoff_s: float = 0.5,
        max_backoff_s: float = 8.0,
        response_format: str = "auto",
        defaults: ChatDefaults | None = None,
        trace: TraceSink | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__(defaults=defaults, trace=trace)
        check_base_url(base_url)
        if response_format not in FORMATS:
            raise ConfigError(f"response_format must be one of {', '.join(FORMATS)}, got {response_format!r}")
        if retries < 0 or timeout_s <= 0:
            raise ConfigError("retries must be >= 0 and timeout_s > 0")
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.api_key_env = api_key_env
        self.timeout_s = timeout_s
        self.retries = retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.response_format = response_format
        self._accepted_format: str | None = None
        self._sleep = sleep

    @property
    def model_id(self) -> str:
        return self.model or "server-default"

    @property
    def endpoint(self) -> str:
        """The chat completions URL."""
        return f"{self.base_url}/chat/completions"

    def __repr__(self) -> str:
        return (
            f"OpenAIHttpBackend(base_url={_safe_url(self.base_url)!r}, model={self.model!r}, "
            f"api_key_env={self.api_key_env!r}, response_format={self.response_format!r})"
        )

    def _complete(self, request: ChatRequest) -> Completion:
        failure: _HttpFailure | None = None
        formats = self._formats(request)
        for index, fmt in enumerate(formats):
            outcome = self._post(self._body(request, fmt))
            if isinstance(outcome, dict):
                if self.response_format == "auto" and request.schema is not None:
                    self._accepted_format = fmt
                return self._completion(outcome)
            failure = outcome
            if not (outcome.refused_format and index + 1 < len(formats)):
                break
            logger.info(
                "server refused response_format %s (HTTP %d), trying %s", fmt, outcome.status, formats[index + 1]
            )
        assert failure is not None
        raise BackendError(f"{_safe_url(self.endpoint)} answered HTTP {failure.status}: {failure.message}")

    def _formats(self, request: ChatRequest) -> tuple[str, ...]:
        """The response formats to try, in order, for this request."""
        if request.schema is None:
            return ("none",)
        if self.response_format != "auto":
            return (self.response_format,)
        if self._accepted_format is not None:
            return (self._accepted_format,)
        return AUTO_FORMATS

    def _body(self, request: ChatRequest, fmt: str) -> dict[str, Any]:
        """The JSON request body for `request`, asking for JSON the way `fmt` says."""
        body: dict[str, Any] = {
            "messages": list(request.messages),
            "temperature": request.temperature,
            "seed": request.seed,
            "max_tokens": request.max_tokens,
            "stream": False,
        }
        if self.model is not None:
            body["model"] = self.model
        schema = request.schema
        if schema is not None and fmt == "json_schema":
            body["response_format"] = {"type": "json_schema", "json_schema": {"name": "answer", "schema": schema}}
        elif schema is not None and fmt == "json_object":
            body["response_format"] = {"type": "json_object", "schema": schema}
        elif schema is not None and fmt == "grammar":
            body["grammar"] = schema_to_gbnf(schema)
        return body

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self.api_key_env:
            headers["Authorization"] = f"Bearer {api_key(self.api_key_env)}"
        return headers

    def _post(self, body: dict[str, Any]) -> dict[str, Any] | _HttpFailure:
        """POST `body`, retrying transient failures; the parsed reply or an HTTP failure.

        Raises
        ------
        BackendError
            When the server stays unreachable (or keeps failing) after every retry.
        """
        data = json.dumps(body).encode("utf-8")
        attempts = self.retries + 1
        reason = ""
        for attempt in range(attempts):
            logger.debug("POST %s attempt %d/%d", _safe_url(self.endpoint), attempt + 1, attempts)
            retry_after: float | None = None
            try:
                status, headers, raw = self._send(data, self._headers())
            except (TimeoutError, OSError, http.client.HTTPException) as exc:
                reason = self._redact(str(exc) or type(exc).__name__)
            else:
                if 300 <= status < 400:
                    return _HttpFailure(status, "a redirect, not followed: the API key is sent to the configured "
                                                "base URL only")
                if status >= 400 or status < 200:
                    failure = _HttpFailure(status, _error_text(raw, self._redact_tree))
                    if status not in RETRY_STATUSES or failure.refused_format:
                        return failure
                    reason = f"HTTP {status}: {failure.message}"
                    retry_after = _retry_after(headers.get("Retry-After"))
                else:
                    return self._parse_body(raw)
            if attempt + 1 < attempts:
                delay = min(self.max_backoff_s, retry_after if retry_after is not None else self.backoff_s * 2**attempt)
                logger.warning(
                    "%s failed (%s); retry %d/%d in %.2fs",
                    _safe_url(self.endpoint),
                    reason,
                    attempt + 1,
                    self.retries,
                    delay,
                )
                self._sleep(delay)
        raise BackendError(f"{_safe_url(self.endpoint)} failed after {attempts} attempt(s): {reason}")

    def _send(self, data: bytes, headers: dict[str, str]) -> tuple[int, http.client.HTTPMessage, bytes]:
        """One POST to the endpoint itself, within a total deadline of ``timeout_s``.

        No redirect is followed and no proxy is used, so the key goes to the base URL's
        host and port only. Every socket read and write waits at most for what is left
        of the deadline, so a server that drips its reply cannot hold the call longer.
        The body is read up to ``MAX_REPLY_BYTES`` (a longer reply is malformed).
        """
        parts = urllib.parse.urlsplit(self.endpoint)
        deadline = time.monotonic() + self.timeout_s
        conn = _DeadlineConnection(parts.scheme == "https", parts.hostname or "", parts.port, deadline)
        try:
            path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
            conn.request("POST", path, body=data, headers=headers)
            response = conn.getresponse()
            chunks: list[bytes] = []
            size = 0
            while size <= MAX_REPLY_BYTES and (chunk := response.read1(65536)):
                chunks.append(chunk)
                size += len(chunk)
            return response.status, response.headers, b"".join(chunks)[: MAX_REPLY_BYTES + 1]
        except TimeoutError:
            raise TimeoutError(f"no complete reply within {self.timeout_s:g} s") from None
        finally:
            conn.close()

    def _parse_body(self, raw: bytes) -> dict[str, Any]:
        """The JSON object of a 2xx reply, with the key masked in every string of it."""
        if len(raw) > MAX_REPLY_BYTES:
            return {"_invalid_body": f"a reply of more than {MAX_REPLY_BYTES} bytes"}
        try:
            reply = json.loads(raw)
        except (ValueError, RecursionError):
            return {"_invalid_body": shorten(self._redact(raw.decode("utf-8", "replace")), 200)}
        if not isinstance(reply, dict):
            return {"_invalid_body": "not a JSON object"}
        return self._redact_tree(reply)

    def _completion(self, reply: dict[str, Any]) -> Completion:
        """Read a chat completions reply; any malformed field makes it an ``error`` completion."""
        model = reply.get("model")
        model = model[:200] if isinstance(model, str) and model else self.model_id
        try:
            if "_invalid_body" in reply:
                raise _Malformed(str(reply["_invalid_body"]))
            choices = reply.get("choices")
            if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
                raise _Malformed("no choices[0].message.content")
            choice = choices[0]
            message = choice.get("message")
            if not isinstance(message, dict):
                raise _Malformed("choices[0].message is not an object")
            text = message.get("content")
            text = "" if text is None else text
            if not isinstance(text, str):
                raise _Malformed(f"choices[0].message.content is a {type(text).__name__}, not a string")
            if len(text) > MAX_ANSWER_CHARS:
                raise _Malformed(f"an answer of {len(text)} characters, more than {MAX_ANSWER_CHARS}")
            finish = choice.get("finish_reason") or "stop"
            if not isinstance(finish, str):
                raise _Malformed("choices[0].finish_reason is not a string")
            usage = _field_object(reply, "usage")
            details = _field_object(usage, "prompt_tokens_details")
            prompt, completion = _count(usage, "prompt_tokens"), _count(usage, "completion_tokens")
            cached = _count(details, "cached_tokens")
        except _Malformed as exc:
            return Completion("", "error", 0, 0, model, error=f"malformed server reply: {exc}")
        error = None if finish in ("stop", "length") else f"server finish_reason {finish[:40]!r}"
        return Completion(
            text=text,
            finish_reason=finish if error is None else "error",
            prompt_tokens=prompt,
            completion_tokens=completion,
            model=model,
            error=error,
            cached_tokens=cached,
        )

    def _redact_tree(self, value: Any) -> Any:
        """`value` (parsed JSON) with the key masked in every string, keys included."""
        if isinstance(value, str):
            return self._redact(value)
        if isinstance(value, list):
            return [self._redact_tree(v) for v in value]
        if isinstance(value, dict):
            return {self._redact(str(k)): self._redact_tree(v) for k, v in value.items()}
        return value

    def _redact(self, text: str) -> str:
        """`text` with the API key (if any is set, as set and as sent) masked."""
        raw = os.environ.get(self.api_key_env, "") if self.api_key_env else ""
        for key in sorted({raw, raw.strip()}, key=len, reverse=True):
            text = text.replace(key, MASK) if len(key) >= 4 else text
        return text


class _Deadline:
    """Bounds every wait of a socket by what is left of one shared deadline (a mixin)."""

    deadline = math.inf

    def _arm(self) -> None:
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("deadline passed")
        self.settimeout(left)  # type: ignore[attr-defined]

    def recv_into(self, *args: Any, **kwargs: Any) -> int:
        self._arm()
        return super().recv_into(*args, **kwargs)  # type: ignore[misc]

    def recv(self, *args: Any, **kwargs: Any) -> bytes:
        self._arm()
        return super().recv(*args, **kwargs)  # type: ignore[misc]

    def sendall(self, *args: Any, **kwargs: Any) -> None:
        self._arm()
        super().sendall(*args, **kwargs)  # type: ignore[misc]


class _DeadlineSocket(_Deadline, socket.socket):
    """A socket whose every wait is bounded by what is left of one shared deadline."""


class _DeadlineSSLSocket(_Deadline, ssl.SSLSocket):
    """The TLS counterpart of :class:`_DeadlineSocket`."""


class _DeadlineConnection(http.client.HTTPConnection):
    """An HTTP(S) connection to one host whose socket keeps a total deadline."""

    def __init__(self, tls: bool, host: str, port: int | None, deadline: float) -> None:
        super().__init__(host, port or (443 if tls else 80), timeout=max(1e-3, deadline - time.monotonic()))
        self.tls, self.deadline = tls, deadline

    def connect(self) -> None:
        raw = socket.create_connection((self.host, self.port), max(1e-3, self.deadline - time.monotonic()))
        if self.tls:
            context = ssl.create_default_context()
            context.sslsocket_class = _DeadlineSSLSocket
            raw.settimeout(max(1e-3, self.deadline - time.monotonic()))
            sock: Any = context.wrap_socket(raw, server_hostname=self.host)
        else:
            sock = _DeadlineSocket(raw.family, raw.type, raw.proto, fileno=raw.detach())
        sock.deadline = self.deadline
        self.sock = sock


class _Malformed(Exception):
    """A field of a server reply that is missing or of the wrong type or size."""


def _field_object(obj: dict[str, Any], key: str) -> dict[str, Any]:
    """``obj[key]`` when it is an object; {} when absent or null."""
    value = obj.get(key)
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _Malformed(f"{key} is a {type(value).__name__}, not an object")
    return value


def _count(obj: dict[str, Any], key: str) -> int:
    """A token count: a whole number within [0, MAX_TOKENS_REPORTED]; 0 when absent."""
    value = obj.get(key)
    if value is None:
        return 0
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _Malformed(f"{key} is a {type(value).__name__}, not a number")
    if not (0 <= value <= MAX_TOKENS_REPORTED and float(value).is_integer()):
        raise _Malformed(f"{key} = {value!r} is not a token count")
    return int(value)


def _error_text(body: bytes, redact: Callable[[Any], Any]) -> str:
    """The server's error message from an HTTP error reply, secrets masked, then shortened.

    The whole body is read and masked before anything is cut: a key that straddled the
    cut would otherwise leave its first part in the message.
    """
    text = redact(body.decode("utf-8", "replace"))
    try:
        data = redact(json.loads(body))  # masked again once parsed: JSON may escape a key's characters
        message = data.get("error", data) if isinstance(data, dict) else data
        if isinstance(message, dict):
            message = message.get("message", message)
        text = message if isinstance(message, str) else json.dumps(message)
    except (ValueError, RecursionError):
        pass
    return shorten(str(text).strip() or "no message", 300)


def shorten(text: str, limit: int) -> str:
    """`text` cut to `limit` characters (give it masked text: cutting comes last).

    >>> shorten("abcdef", 4), shorten("abc", 4)
    ('abc…', 'abc')
    """
    return text if len(text) <= limit else text[: limit - 1] + "…"


def api_key(variable: str) -> str:
    """The API key held by the environment variable `variable`, fit to go in a header.

    Whitespace around it (a trailing newline from ``$(cat keyfile)``) is stripped; a key
    with whitespace or control characters inside, or characters outside printable ASCII,
    is refused. No message ever contains the key or any part of it.
    """
    key = os.environ.get(variable, "").strip()
    if not key:
        raise BackendError(f"environment variable {variable} (api_key_env) is not set or empty")
    if not all("!" <= ch <= "~" for ch in key):
        raise BackendError(f"the API key in {variable} has whitespace, control or non-ASCII characters inside; "
                           "an HTTP header cannot carry it (the key is not shown)")
    return key


def check_base_url(base_url: str | None) -> None:
    """Refuse a base URL that is absent or not a plain http(s) URL with a host (ConfigError)."""
    if not base_url:
        raise ConfigError("the openai backend needs a base URL (--base-url or base_url in the config file)")
    if not isinstance(base_url, str) or not all(" " < ch < "\x7f" for ch in base_url):
        raise ConfigError("base_url must be an http(s) URL like http://127.0.0.1:8080/v1 without spaces, control or "
                          f"non-ASCII characters; got {redact_url(str(base_url))!r}")
    try:
        parsed = urllib.parse.urlsplit(base_url)
        ok = parsed.scheme in ("http", "https") and bool(parsed.hostname)
        parsed.port  # noqa: B018 - raises ValueError on a port out of range
    except ValueError:
        ok = False
    if not ok:
        try:
            safe = _safe_url(base_url)
        except ValueError:
            safe = base_url if "@" not in base_url else "(a URL with credentials)"
        raise ConfigError(f"base_url must be an http(s) URL like http://127.0.0.1:8080/v1, got {safe!r}")


def _retry_after(value: str | None) -> float | None:
    """Seconds from a ``Retry-After`` header given in seconds; None otherwise."""
    try:
        return max(0.0, float(value)) if value is not None else None
    except ValueError:
        return None


def _safe_url(url: str) -> str:
    """`url` with its user-info and secret-looking query values masked (:func:`controlagent.catalog.redact.redact_url`)."""
    return redact_url(url)


def from_config(config: Any, trace: TraceSink | None = None) -> OpenAIHttpBackend:
    """Make an :class:`OpenAIHttpBackend` from an :class:`~controlagent.catalog.config.LLMConfig`."""
    if not config.base_url:
        raise ConfigError("the openai backend needs a base URL (--base-url or base_url in the config file)")
    return OpenAIHttpBackend(
        config.base_url,
        config.model,
        api_key_env=config.api_key_env,
        timeout_s=config.timeout_s,
        retries=config.retries,
        response_format=config.response_format,
        defaults=ChatDefaults(config.temperature, config.seed, config.max_tokens),
        trace=trace,
    )
