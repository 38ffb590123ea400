"""``python -m controlagent.llm.serve``: llama_cpp.server with controlagent's loading rules.

It takes exactly the arguments of ``python -m llama_cpp.server`` and adds three things:
``--model`` may be a registry name (resolved and sha256-checked first); ``--lora_path``
may be a registry adapter name (resolved and checked the same way, and refused when it
was registered for another base model) or ``none`` (no adapter); and models load with the
same buffer-type choice as the in-process backend (see
:func:`controlagent.llm.llamacpp.extra_buffers_enabled`); on machines where llama.cpp's
AMX kernels crash, a plain ``python -m llama_cpp.server`` dies on its first request.

A bad ``--model`` or ``--lora_path`` is refused with one line on stderr and exit status
2, before the server starts. Unlike ``controlagent design``, the server loads no adapter
unless ``--lora_path`` names one.
"""

from __future__ import annotations

import sys
from pathlib import Path

from controlagent.catalog.models import (
    ModelError,
    ResolvedModel,
    check_adapter_file,
    check_model_file,
    load_registry,
    resolve_model,
)

#: The llama_cpp.server flags whose value controlagent resolves.
MODEL, LORA = "--model", "--lora_path"


def _values(argv: list[str], flag: str) -> list[tuple[int, str]]:
    """(index of the value, value) for every ``flag VALUE`` and ``flag=VALUE`` in `argv`."""
    found = []
    for index, argument in enumerate(argv):
        if argument == flag and index + 1 < len(argv):
            found.append((index + 1, argv[index + 1]))
        elif argument.startswith(flag + "="):
            found.append((index, argument.removeprefix(flag + "=")))
    return found


def _set(argv: list[str], index: int, flag: str, value: str) -> None:
    argv[index] = f"{flag}={value}" if argv[index].startswith(flag + "=") else value


def _model(value: str) -> ResolvedModel:
    model = resolve_model(value)
    check_model_file(model)
    return model


def _adapter(value: str, model: ResolvedModel | None) -> Path:
    """The verified file of a LoRA adapter given as a registry name or a GGUF path."""
    registry = load_registry()
    resolved = resolve_model(value, registry)
    if value in registry.entries and resolved.kind != "adapter":
        raise ModelError(f"--lora_path {value!r} is a model, not a LoRA adapter; "
                         "see `controlagent models list` for the adapters")
    if model is not None and resolved.base is not None and model.name in registry.entries \
            and resolved.base != model.name:
        raise ModelError(f"--lora_path {value!r} is an adapter for {resolved.base!r}, not for the model "
                         f"{model.name!r}")
    check_adapter_file(resolved, model)
    return resolved.path


def resolve_arguments(argv: list[str]) -> list[str]:
    """`argv` with registry names after ``--model`` and ``--lora_path`` replaced by verified paths.

    ``--lora_path none`` (any case) is dropped. Raises :class:`ModelError` for a name
    that is neither registered nor a GGUF file, a model given as an adapter, or an
    adapter registered for another base model.
    """
    resolved = list(argv)
    model = None
    for index, value in _values(resolved, MODEL):
        model = _model(value)
        _set(resolved, index, MODEL, str(model.path))
    drop: list[int] = []
    for index, value in _values(resolved, LORA):
        if value.lower() == "none":
            drop += [index] if resolved[index].startswith(LORA + "=") else [index - 1, index]
        else:
            _set(resolved, index, LORA, str(_adapter(value, model)))
    return [a for i, a in enumerate(resolved) if i not in drop]


_resolve_model_argument = resolve_arguments  # its earlier name


def main(argv: list[str] | None = None) -> None:
    """Run the llama.cpp OpenAI-compatible server (exit 2 on a bad model or adapter)."""
    from controlagent.llm.runtime import import_llama_cpp, model_loading

    try:
        arguments = resolve_arguments(sys.argv[1:] if argv is None else argv)
    except ModelError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    import_llama_cpp()
    from llama_cpp.server.__main__ import main as server_main

    sys.argv = ["llama_cpp.server", *arguments]
    with model_loading():
        server_main()


if __name__ == "__main__":
    main()
