"""``python -m controlagent.llm.serve``: llama_cpp.server with controlagent's loading rules.

It takes exactly the arguments of ``python -m llama_cpp.server`` and adds two things:
``--model`` may be a registry name (resolved and sha256-checked first), and models load
with the same buffer-type choice as the in-process backend (see
:func:`controlagent.llm.llamacpp.extra_buffers_enabled`); on machines where llama.cpp's
AMX kernels crash, a plain ``python -m llama_cpp.server`` dies on its first request.
"""

from __future__ import annotations

import sys
from pathlib import Path

from controlagent.models import resolve_model


def _resolve_model_argument(argv: list[str]) -> list[str]:
    """`argv` with a registry name after ``--model`` replaced by its verified file path."""
    resolved = list(argv)
    for index, argument in enumerate(resolved):
        if argument == "--model" and index + 1 < len(resolved):
            resolved[index + 1] = _model_path(resolved[index + 1])
        elif argument.startswith("--model="):
            resolved[index] = "--model=" + _model_path(argument.removeprefix("--model="))
    return resolved


def _model_path(value: str) -> str:
    return value if Path(value).is_file() else str(resolve_model(value).path)


def main(argv: list[str] | None = None) -> None:
    """Run the llama.cpp OpenAI-compatible server."""
    from controlagent.llm.runtime import import_llama_cpp, model_loading

    arguments = _resolve_model_argument(sys.argv[1:] if argv is None else argv)
    import_llama_cpp()
    from llama_cpp.server.__main__ import main as server_main

    sys.argv = ["llama_cpp.server", *arguments]
    with model_loading():
        server_main()


if __name__ == "__main__":
    main()
