"""Chat backends behind one interface: in-process llama.cpp, OpenAI-compatible HTTP.

Make a backend with :func:`make_backend` and call :meth:`ChatBackend.chat`::

    from controlagent.llm import make_backend

    llm = make_backend()  # config file defaults: in-process llama.cpp, embedded model
    result = llm.chat(messages, schema=schema, temperature=0.2, seed=1, max_tokens=256)
    if result.ok:
        use(result.parsed)

Importing this package is cheap: llama_cpp is imported only when an in-process
backend is made.
"""

from controlagent.catalog.config import ConfigError
from controlagent.llm.base import ChatBackend, ChatDefaults, ChatRequest, ChatResult, Completion, Message, TraceRecord
from controlagent.llm.errors import BackendError, LLMError, SchemaError
from controlagent.llm.factory import available_backends, make_backend, register_backend
from controlagent.llm.trace import JsonlTrace, MemoryTrace

__all__ = [
    "BackendError",
    "ChatBackend",
    "ChatDefaults",
    "ChatRequest",
    "ChatResult",
    "Completion",
    "ConfigError",
    "JsonlTrace",
    "LLMError",
    "MemoryTrace",
    "Message",
    "SchemaError",
    "TraceRecord",
    "available_backends",
    "make_backend",
    "register_backend",
]
