"""Config file loading, the backend factory and its plugin registry, import cost."""


from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from controlagent.catalog.config import ConfigError, LLMConfig, cache_dir, config_dir, config_file, load_config
from controlagent.llm import ChatBackend, ChatRequest, Completion, make_backend, register_backend
from controlagent.llm.factory import _BACKENDS, available_backends, backend_info
from controlagent.llm.openai_http import OpenAIHttpBackend


def write_config(home: Path, text: str) -> Path:
    path = home / "home" / "config.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_locations_follow_the_environment(isolated_home: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert config_dir() == isolated_home / "home"
    assert config_file() == isolated_home / "home" / "config.toml"
    assert cache_dir() == isolated_home / "cache"
    monkeypatch.setenv("CONTROLAGENT_CONFIG", str(isolated_home / "other.toml"))
    assert config_file() == isolated_home / "other.toml"


def test_missing_default_config_gives_defaults(isolated_home: Path) -> None:
    assert load_config() == LLMConfig()
    assert LLMConfig().n_ctx == 4096


def test_config_file_sets_defaults(isolated_home: Path) -> None:
    write_config(
        isolated_home,
        '[llm]\nbackend = "openai"\nbase_url = "http://127.0.0.1:8080/v1"\napi_key_env = "MY_KEY"\n'
        "temperature = 0.5\nseed = 7\nn_ctx = 8192\n\n[other]\nleft = 'alone'\n",
    )
    config = load_config()
    assert (config.backend, config.base_url, config.api_key_env) == ("openai", "http://127.0.0.1:8080/v1", "MY_KEY")
    assert (config.temperature, config.seed, config.n_ctx) == (0.5, 7, 8192)


@pytest.mark.parametrize(
    "text, message",
    [
        ("[llm]\nmodle = 'x'\n", "unknown key"),
        ("[llm]\nn_ctx = '4096'\n", "wrong type"),
        ("[llm]\nseed = true\n", "wrong type"),
        ("[llm]\nresponse_format = 'xml'\n", "response_format"),
        ("[llm]\napi_key_env = 'sk-abc def'\n", "NAME of an environment variable"),
        ("[llm\n", "cannot read"),
    ],
)
def test_bad_config_is_a_clear_error(isolated_home: Path, text: str, message: str) -> None:
    write_config(isolated_home, text)
    with pytest.raises(ConfigError, match=message):
        load_config()


def test_explicitly_named_missing_config_is_an_error(isolated_home: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONTROLAGENT_CONFIG", str(isolated_home / "nope.toml"))
    with pytest.raises(ConfigError, match="does not exist"):
        load_config()


def test_flags_override_the_config_file(isolated_home: Path) -> None:
    write_config(isolated_home, '[llm]\nbackend = "openai"\nbase_url = "http://127.0.0.1:1/v1"\nmodel = "a"\n')
    backend = make_backend(base_url="http://127.0.0.1:2/v1", api_key_env="K", temperature=0.9)
    assert isinstance(backend, OpenAIHttpBackend)
    assert (backend.base_url, backend.model, backend.api_key_env) == ("http://127.0.0.1:2/v1", "a", "K")
    assert backend.defaults.temperature == 0.9


def test_openai_backend_needs_a_url(isolated_home: Path) -> None:
    with pytest.raises(ConfigError, match="base URL"):
        make_backend("openai")


def test_unknown_backend_lists_the_known_ones(isolated_home: Path) -> None:
    with pytest.raises(ConfigError, match=r"available: .*llamacpp.*openai"):
        make_backend("nonsense")


class EchoBackend(ChatBackend):
    """A plugin backend answering with the last user message, as the agents' expert would."""

    name = "echo"

    def __init__(self, config: LLMConfig) -> None:
        super().__init__()
        self.config = config

    @property
    def model_id(self) -> str:
        return "echo"

    def _complete(self, request: ChatRequest) -> Completion:
        return Completion(request.messages[-1]["content"], "stop", 1, 1, "echo")


def test_plugins_register_by_name(isolated_home: Path) -> None:
    register_backend("echo-test", lambda config, trace: EchoBackend(config))
    try:
        assert "echo-test" in available_backends()
        backend = make_backend("echo-test", model="m")
        assert isinstance(backend, EchoBackend) and backend.config.model == "m"
        result = backend.chat(
            [{"role": "user", "content": '{"a": 1}'}],
            schema={"type": "object", "properties": {"a": {"type": "integer"}}},
        )
        assert result.ok and result.parsed == {"a": 1}
        with pytest.raises(ConfigError, match="already registered"):
            register_backend("echo-test", lambda config, trace: EchoBackend(config))
    finally:
        _BACKENDS.pop("echo-test", None)


def test_the_rules_are_backends_of_the_one_registry(isolated_home: Path) -> None:
    assert {"llamacpp", "openai", "expert", "stepwise", "hand-rule"} <= set(available_backends())
    assert backend_info("stepwise").rule and backend_info("hand-rule").protocols == ("paper",)
    assert not backend_info("openai").rule and backend_info("openai").remote
    with pytest.raises(ConfigError, match="'expert' is a rule with no language model"):
        make_backend("expert")


def test_help_and_listing_do_not_import_llama_cpp(isolated_home: Path) -> None:
    code = (
        "import sys\n"
        "from typer.testing import CliRunner\n"
        "from controlagent.cli.app import app\n"
        "runner = CliRunner()\n"
        "assert runner.invoke(app, ['--help']).exit_code == 0\n"
        "assert runner.invoke(app, ['models', 'list']).exit_code == 0\n"
        "import controlagent.llm\n"
        "print(sorted(m for m in sys.modules if m.startswith('llama_cpp')))\n"
    )
    output = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert output.stdout.strip() == "[]", output.stderr


@pytest.mark.llm
def test_default_backend_is_the_embedded_model(local_backend: ChatBackend) -> None:
    backend = make_backend(n_ctx=2048)
    assert backend.model_id == "smollm2-135m-instruct+controlagent-smollm2-135m"  # the shipped agent
    assert backend.chat([{"role": "user", "content": "Hi"}], max_tokens=4).completion_tokens > 0
