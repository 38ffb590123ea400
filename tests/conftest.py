"""Shared pytest configuration and fixtures (the LLM and registry ones build on ``llm_fixtures``)."""

from __future__ import annotations

import os
import secrets
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, settings
from llm_fixtures import KEY_ENV, SMOLLM2, LlamaServer, free_port, needs_llama_cpp, smollm2_file, stop, wait_ready

settings.register_profile("default", deadline=None, max_examples=150,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("default")


def pytest_sessionfinish(session, exitstatus):  # noqa: ARG001 - pytest's hook signature
    """Close every llama.cpp model before the interpreter shuts down (no ``Llama.__del__`` noise)."""
    import gc
    import sys

    if "controlagent.llm.llamacpp" in sys.modules:
        sys.modules["controlagent.llm.llamacpp"].release_models()
    gc.collect()


@pytest.fixture(scope="session")
def llm_dirs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Session-wide config and cache folders in a temp dir, so no test touches ~/.config."""
    root = tmp_path_factory.mktemp("controlagent-llm")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("CONTROLAGENT_HOME", str(root / "home"))
        patch.setenv("CONTROLAGENT_CACHE", str(root / "cache"))
        patch.delenv("CONTROLAGENT_CONFIG", raising=False)
        yield root


@pytest.fixture()
def isolated_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Fresh, empty config and cache folders for one test."""
    monkeypatch.setenv("CONTROLAGENT_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("CONTROLAGENT_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("CONTROLAGENT_CONFIG", raising=False)
    return tmp_path


@pytest.fixture(scope="session")
def local_backend(llm_dirs: Path) -> Iterator[Any]:
    """The bare embedded model (no adapter), loaded in-process once for the session."""
    needs_llama_cpp()
    from controlagent.llm.llamacpp import LlamaCppBackend

    backend = LlamaCppBackend(SMOLLM2, n_ctx=2048, adapter="none")
    yield backend
    backend.close()


@pytest.fixture(scope="session")
def llama_server(llm_dirs: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[LlamaServer]:
    """``python -m controlagent.llm.serve`` (llama_cpp.server) on 127.0.0.1 with an API key.

    The key is random per session and handed to the server in its environment. The
    fixture waits (bounded) until the server answers an authenticated request and kills
    it at the end.
    """
    needs_llama_cpp()
    port = free_port()
    secret = "sk-test-" + secrets.token_hex(16)
    log = tmp_path_factory.mktemp("llama-server") / "server.log"
    env = {**os.environ, "API_KEY": secret}
    command = [
        sys.executable, "-m", "controlagent.llm.serve", "--model", str(smollm2_file()),
        "--host", "127.0.0.1", "--port", str(port), "--n_ctx", "2048", "--verbose", "False",
    ]  # fmt: skip
    with log.open("wb") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=env)
    base_url = f"http://127.0.0.1:{port}/v1"
    try:
        wait_ready(process, base_url, secret, log, deadline=time.monotonic() + 90)
        yield LlamaServer(base_url, secret, log)
    finally:
        stop(process)


@pytest.fixture(scope="session")
def server_backend(llama_server: LlamaServer) -> Iterator[Any]:
    """An HTTP backend talking to the session's llama server, key taken from the env."""
    from controlagent.llm.openai_http import OpenAIHttpBackend

    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(KEY_ENV, llama_server.secret)
        yield OpenAIHttpBackend(llama_server.base_url, "smollm2", api_key_env=KEY_ENV, timeout_s=60, retries=1)
