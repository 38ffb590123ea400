"""The API key never leaves in part: masked before any message is cut, on every path.

A real HTTP server on 127.0.0.1 echoes the key the client sent inside a long error
message, at every offset, as a JSON 400, a JSON 500 (so through the retry path and its
warning lines) and a text/plain body; no fragment of 8 or more characters of the key may
reach the exception, the log, the CLI's output or any file of the run.
"""

from __future__ import annotations

import json
import logging
import secrets
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest
from llm_fixtures import KEY_ENV
from typer.testing import CliRunner

from controlagent.cli.app import app
from controlagent.llm.errors import BackendError
from controlagent.llm.openai_http import OpenAIHttpBackend

KEY = "sk-" + secrets.token_hex(20)  # hex: no fragment of it can come from the padding below
LONG = 2400  # longer than both cuts the client once made (2000 bytes read, 300 characters kept)
USER = [{"role": "user", "content": "hi"}]


def fragments(text: str, key: str = KEY, n: int = 8) -> list[str]:
    """The pieces of ``key`` of ``n`` characters found in ``text``."""
    return [key[i:i + n] for i in range(len(key) - n + 1) if key[i:i + n] in text]


@dataclass
class Reply:
    """What the server answers next: status, content type, and where the key goes in the message."""

    status: int = 400
    content_type: str = "application/json"
    offset: int = 0


class EchoServer:
    """A 127.0.0.1 server that puts the key it was sent into a long error message."""

    def __init__(self) -> None:
        self.reply = Reply()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 - http.server's name
                self.rfile.read(int(self.headers.get("Content-Length", 0)))
                key = self.headers.get("Authorization", "").removeprefix("Bearer ")
                r = outer.reply
                message = ("." * r.offset + key + "~" * LONG)[:LONG]
                payload = (json.dumps({"error": {"message": message}}) if r.content_type == "application/json"
                           else message).encode()
                self.send_response(r.status)
                self.send_header("Content-Type", r.content_type)
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)

            def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
                return

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.base_url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    def __enter__(self) -> "EchoServer":
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(timeout=5)


@pytest.fixture(scope="module")
def echo() -> Iterator[EchoServer]:
    with EchoServer() as server:
        yield server


def failure_text(server: EchoServer, reply: Reply, caplog: pytest.LogCaptureFixture) -> str:
    """The exception message and every log line of one failing chat call."""
    server.reply = reply
    caplog.clear()
    backend = OpenAIHttpBackend(server.base_url, "m", api_key_env=KEY_ENV, retries=1, timeout_s=5, sleep=lambda s: None)
    with pytest.raises(BackendError) as info:
        backend.chat(USER)
    return str(info.value) + "\n" + "\n".join(r.getMessage() for r in caplog.records)


def test_the_key_at_every_offset_of_a_long_error_message_is_masked(
        echo: EchoServer, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(KEY_ENV, KEY)
    caplog.set_level(logging.DEBUG, logger="controlagent.llm.http")
    leaks = {}
    for offset in range(LONG - len(KEY) + 1):
        text = failure_text(echo, Reply(400, "application/json", offset), caplog)
        if fragments(text):
            leaks[offset] = fragments(text)
    assert leaks == {}
    # the mask is there when the key was inside what is shown, and the message is still cut
    text = failure_text(echo, Reply(400, "application/json", 10), caplog)
    assert "[redacted]" in text and len(text) < 600


@pytest.mark.parametrize("status, content_type", [(500, "application/json"), (400, "text/plain"),
                                                  (503, "text/plain")])
def test_retries_warnings_and_plain_text_bodies_mask_the_key_too(
        echo: EchoServer, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch,
        status: int, content_type: str) -> None:
    monkeypatch.setenv(KEY_ENV, KEY)
    caplog.set_level(logging.DEBUG, logger="controlagent.llm.http")
    offsets = [*range(0, LONG - len(KEY) + 1, 7), *range(250, 310), *range(1950, 2010)]
    leaks = {o: f for o in offsets if (f := fragments(failure_text(echo, Reply(status, content_type, o), caplog)))}
    assert leaks == {}
    if status >= 500:  # the retry path logged its warning, masked
        text = failure_text(echo, Reply(status, content_type, 5), caplog)
        assert "retry 1/1" in text and "[redacted]" in text


def test_a_key_whose_characters_json_escapes_is_masked(echo: EchoServer, caplog: pytest.LogCaptureFixture,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    key = 'sk-"quoted"/\\slash-' + secrets.token_hex(8)
    monkeypatch.setenv(KEY_ENV, key)
    for offset in (0, 280, 295, 1990):
        text = failure_text(echo, Reply(400, "application/json", offset), caplog)
        assert fragments(text, key) == [], offset


# offsets where the key straddled the old 300-character cut (a JSON body of more than 2000 bytes was cut
# before parsing, so its raw text was shown: the key's offset there is 23 characters later)
@pytest.mark.parametrize("status, content_type, offset", [(400, "application/json", 265), (500, "application/json", 260),
                                                           (400, "text/plain", 290), (400, "application/json", 0)])
def test_eval_run_and_design_show_no_part_of_the_key(echo: EchoServer, isolated_home: Path, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch, status: int,
                                                     content_type: str, offset: int) -> None:
    config = isolated_home / "config.toml"
    config.write_text("[llm]\ntimeout_s = 5\nretries = 1\n")
    monkeypatch.setenv("CONTROLAGENT_CONFIG", str(config))
    monkeypatch.setenv(KEY_ENV, KEY)
    echo.reply = Reply(status, content_type, offset)
    runner = CliRunner()
    run = runner.invoke(app, ["eval", "run", "--out", str(tmp_path / "run"), "--backend", "openai", "--base-url",
                              echo.base_url, "--model", "m", "--api-key-env", KEY_ENV, "--types",
                              "first_order_stable_fast", "--limit", "1", "--max-iter", "1"])
    design = runner.invoke(app, ["design", "1/(s+1)", "--pm", "45", "--ts", "0.1:10", "--backend", "openai",
                                 "--base-url", echo.base_url, "--api-key-env", KEY_ENV, "--max-iter", "1",
                                 "--out", str(tmp_path / "design")])
    for result in (run, design):
        assert result.exit_code == 2 and "Traceback" not in result.output, result.output
        assert f"HTTP {status}" in result.output and fragments(result.output) == [], result.output
    stored = [p for place in (tmp_path / "run", tmp_path / "design") if place.exists()
              for p in place.rglob("*") if p.is_file()]
    assert [p for p in stored if fragments(p.read_text(errors="replace"))] == []
