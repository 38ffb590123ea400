"""Hostile input, broken environments and a misbehaving server: a clear error or a valid result.

Property tests drive the plant parser, the evaluator, the answer parser and the HTTP reply
parser with generated input and assert "a clear error or a valid result, within a time
bound". Fault-injection tests run ``eval run`` (and ``design``) through the real CLI for
each class of failure of issue 12: masked errors and Ctrl-C, untrusted structure, hangs,
output paths, model integrity and the API key. Misbehaving servers are tiny stdlib HTTP
servers on 127.0.0.1.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from llm_fixtures import DESIGN_SCHEMA, KEY_ENV, completion_body, isolated_home  # noqa: F401
from typer.testing import CliRunner

from controlagent import limits
from controlagent.analysis import evaluate
from controlagent.cli import app
from controlagent.errors import ControlAgentError
from controlagent.llm.base import FINISH_REASONS
from controlagent.llm.openai_http import OpenAIHttpBackend
from controlagent.llm.schema import parse_answer, validate
from controlagent.loopshape import loop_shaping
from controlagent.plant import Plant, parse_plant

runner = CliRunner()
SECRET = "sk-reliability-0123456789abcdef"
ROOT = Path(__file__).resolve().parents[1]


def timed(fn: Callable[[], Any], bound_s: float) -> Any:
    """``fn()`` and assert it took less than ``bound_s``."""
    start = time.perf_counter()
    try:
        return fn()
    finally:
        assert time.perf_counter() - start < bound_s


def clean(result: Any, codes: tuple[int, ...] = (2,)) -> str:
    """Assert a CLI result ended with one of ``codes`` and no traceback; its output."""
    text = result.output if hasattr(result, "output") else result.stdout + result.stderr
    assert "Traceback" not in text, text
    code = result.exit_code if hasattr(result, "exit_code") else result.returncode
    assert code in codes, text
    return text


# ----------------------------------------------------------------------------- properties

PLANT_ALPHABET = st.sampled_from(list("s0123456789.+-*/^() e") + ["exp(", "e^(", "1e300", "1e-300", "**"])


@given(st.lists(PLANT_ALPHABET, max_size=80).map("".join))
def test_plant_parser_gives_a_plant_or_a_plant_error(text: str) -> None:
    try:
        plant = timed(lambda: parse_plant(text), 2.0)
    except ControlAgentError as exc:
        assert str(exc)
        return
    assert plant.order <= limits.MAX_DEGREE and 0 <= plant.delay <= limits.MAX_DELAY
    assert all(math.isfinite(c) and abs(c) <= limits.MAX_COEFF for c in plant.num + plant.den)


@given(st.integers(1, 20_000), st.sampled_from(["(", "-", "e^", "[", '{"num":']))
def test_deep_nesting_is_a_plant_error(depth: int, opener: str) -> None:
    closer = {"(": ")", "[": "]"}.get(opener, "")
    text = opener * depth + "1/(s+1)" + closer * depth
    try:
        timed(lambda: parse_plant(text), 2.0)
    except ControlAgentError:
        return
    assert depth <= limits.MAX_NESTING


coeff = st.floats(1e-3, 1e3).flatmap(lambda m: st.sampled_from([m, -m, 0.0]))


@settings(max_examples=60)
@given(st.lists(coeff, min_size=1, max_size=4), st.lists(coeff, min_size=2, max_size=6),
       st.one_of(st.just(0.0), st.floats(0, 5)), st.floats(-3, 3), st.floats(0, 100),
       st.one_of(st.none(), st.floats(1, 100)))
def test_evaluator_gives_a_measurement_or_a_clear_error_in_bounded_time(
    num: list[float], den: list[float], delay: float, log_w: float, beta_b: float, beta_l: float | None
) -> None:
    try:
        plant = Plant.from_coeffs(num, den, delay)
        perf = timed(lambda: evaluate(plant, loop_shaping(plant, 10.0**log_w, beta_b, beta_l)), 10.0)
    except ControlAgentError as exc:
        assert str(exc)
        return
    json.dumps(perf.to_dict(), allow_nan=False)


@given(st.one_of(st.text(max_size=300), st.from_regex(r'\{"design": ?"[^"]{0,20}", ?"parameter": ?\[.{0,30}\]\}')))
def test_answer_parser_gives_a_value_or_an_error(text: str) -> None:
    value, error = timed(lambda: parse_answer(text), 1.0)
    assert (error is None) != (value is None) or (error is None and value is None and text.strip() == "null")
    if error is None:
        assert isinstance(validate(value, DESIGN_SCHEMA), list)


json_value = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=20,
)
reply_like = st.fixed_dictionaries({}, optional={
    "model": json_value,
    "usage": st.one_of(json_value, st.fixed_dictionaries({}, optional={
        "prompt_tokens": json_value | st.just(1e400) | st.just(-1), "completion_tokens": json_value})),
    "choices": st.one_of(json_value, st.lists(st.fixed_dictionaries({}, optional={
        "message": st.one_of(json_value, st.fixed_dictionaries({}, optional={"content": json_value})),
        "finish_reason": json_value}), max_size=2)),
})


@given(reply_like)
def test_http_reply_parser_gives_a_completion_for_any_reply(reply: dict[str, Any]) -> None:
    backend = OpenAIHttpBackend("http://127.0.0.1:9/v1", "m")
    done = timed(lambda: backend._completion(reply), 1.0)
    assert done.finish_reason in FINISH_REASONS and isinstance(done.text, str)
    assert 0 <= done.prompt_tokens <= limits.MAX_TOKENS_REPORTED and isinstance(done.prompt_tokens, int)
    assert (done.finish_reason == "error") == (done.error is not None) or done.error is None


@given(st.binary(max_size=200))
def test_http_body_parser_gives_an_object_for_any_bytes(raw: bytes) -> None:
    assert isinstance(OpenAIHttpBackend("http://127.0.0.1:9/v1")._parse_body(raw), dict)


# ----------------------------------------------------------------------------- misbehaving server

class Misbehaving:
    """A 127.0.0.1 chat server that misbehaves in one chosen way; records every request."""

    def __init__(self, mode: str, answer: str = '{"design": "PI", "parameter": [1.0, 0.5]}',
                 location: str = "") -> None:
        self.mode, self.answer, self.location = mode, answer, location
        self.requests: list[dict[str, str]] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 - http.server's name
                self.rfile.read(int(self.headers.get("Content-Length", 0)))
                outer.requests.append(dict(self.headers))
                outer.reply(self)

            def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
                return

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.base_url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"

    def reply(self, handler: BaseHTTPRequestHandler) -> None:
        key = handler.headers.get("Authorization", "").removeprefix("Bearer ")
        if self.mode == "redirect":
            handler.send_response(307)
            handler.send_header("Location", self.location)
            handler.send_header("Content-Length", "0")
            handler.end_headers()
            return
        if self.mode == "drip":
            handler.send_response(200)
            handler.send_header("Content-Length", "100000")
            handler.end_headers()
            with contextlib.suppress(OSError):
                for _ in range(60):
                    handler.wfile.write(b" ")
                    handler.wfile.flush()
                    time.sleep(0.5)
            return
        body = completion_body(self.answer)
        if self.mode == "echo":
            body = completion_body(self.answer.replace("PI", f"PI {key}"))
            body["model"] = key
            body["echo"] = {"authorization": f"Bearer {key}", "list": [key]}
        elif self.mode == "content-number":
            body["choices"][0]["message"]["content"] = 42
        elif self.mode == "usage-list":
            body["usage"] = [1, 2]
        payload = json.dumps(body).encode()
        handler.send_response(200)
        handler.send_header("Content-Type", "application/json")
        handler.send_header("Content-Length", str(len(payload)))
        handler.end_headers()
        handler.wfile.write(payload)

    def __enter__(self) -> "Misbehaving":
        threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def http_env(isolated_home: Path, monkeypatch: pytest.MonkeyPatch) -> Path:  # noqa: F811
    """The API key in the environment and a config with a short deadline and no retries."""
    config = isolated_home / "config.toml"
    config.write_text("[llm]\ntimeout_s = 1.5\nretries = 0\n")
    monkeypatch.setenv("CONTROLAGENT_CONFIG", str(config))
    monkeypatch.setenv(KEY_ENV, SECRET)
    return isolated_home


def eval_openai(server: Misbehaving, out: Path, *extra: str) -> Any:
    return runner.invoke(app, ["eval", "run", "--out", str(out), "--backend", "openai", "--base-url",
                               server.base_url, "--model", "m", "--api-key-env", KEY_ENV, "--types",
                               "first_order_stable_fast", "--limit", "1", "--max-iter", "2", "--quiet", *extra])


def no_secret_anywhere(*places: Path, texts: tuple[str, ...] = ()) -> None:
    for place in places:
        for path in [place] if place.is_file() else place.rglob("*"):
            if path.is_file():
                assert SECRET not in path.read_text(errors="replace"), path
    for text in texts:
        assert SECRET not in text


# ----------------------------------------------------------------------------- 1. errors and Ctrl-C

@pytest.mark.parametrize("workers", ["1", "2"])
def test_eval_run_ctrl_c_exits_130_and_resumes(workers: str, tmp_path: Path) -> None:
    out = tmp_path / "run"
    command = [sys.executable, "-m", "controlagent.cli", "eval", "run", "--method", "expert", "--out", str(out),
               "--quiet", "--workers", workers]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                               start_new_session=True)
    deadline = time.monotonic() + 60
    results = out / "results.jsonl"
    while not (results.is_file() and results.read_text()):
        assert process.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGINT)  # as a terminal's Ctrl-C does: the whole process group
    stdout, stderr = process.communicate(timeout=30)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr
    rows = (out / "results.jsonl").read_text().splitlines()
    assert rows and all(json.loads(r) for r in rows)


def test_eval_run_backend_failure_is_exit_2_with_one_line(http_env: Path, tmp_path: Path) -> None:
    with Misbehaving("redirect", location="http://127.0.0.1:9/v1/chat/completions") as server:
        for workers in ("1", "2"):
            text = clean(eval_openai(server, tmp_path / f"run{workers}", "--workers", workers))
            assert "HTTP 307" in text and "not followed" in text and "rerun the same command" in text


# ----------------------------------------------------------------------------- 2. untrusted structure

@pytest.mark.parametrize("plant", ["(" * 200 + "s+1" + ")" * 200, '{"num": ' + "[" * 5000 + "]" * 5000 + "}",
                                   "1/(s-1e300)", "exp(-1e9 s)/(s+1)", "1/(s+1)^4999", "x" * 20_000])
def test_hostile_plants_are_one_line_errors(plant: str) -> None:
    result = timed(lambda: runner.invoke(app, ["evaluate", plant, "--omega-l", "1", "--beta-b", "1", "--pm", "30",
                                              "--ts", "0:10"]), 10.0)
    assert clean(result).strip().startswith("error:") and len(result.output.strip().splitlines()) == 1


@pytest.mark.parametrize("options", [["--omega-l", "1e300", "--beta-b", "1"], ["--omega-l", "1e6", "--beta-b", "1"],
                                     ["--num", "1e300", "--den", "1,0"], ["--num", "1", "--den", ",".join(["1"] * 5000)]])
def test_hostile_controllers_end_cleanly_and_fast(options: list[str]) -> None:
    result = timed(lambda: runner.invoke(app, ["evaluate", "exp(-100s)/(s+1)", *options, "--pm", "30", "--ts", "0:10",
                                              "--json"]), 20.0)
    text = clean(result, (0, 1, 2))
    assert "NaN" not in text


@pytest.mark.parametrize("temperature", ["nan", "inf", "-1"])
def test_bad_temperature_is_refused_before_any_work(temperature: str, tmp_path: Path) -> None:
    design = runner.invoke(app, ["design", "1/(s+1)", "--pm", "45", "--ts", "0.1:10", "--backend", "openai",
                                 "--base-url", "http://127.0.0.1:9/v1", "--temperature", temperature,
                                 "--out", str(tmp_path / "d")])
    assert "temperature" in clean(design)
    run = runner.invoke(app, ["eval", "run", "--out", str(tmp_path / "r"), "--temperature", temperature,
                              "--backend", "openai", "--base-url", "http://127.0.0.1:9/v1"])
    assert "temperature" in clean(run) and not (tmp_path / "r").exists()


@pytest.mark.parametrize("mode", ["content-number", "usage-list"])
def test_malformed_replies_are_failed_iterations(mode: str, http_env: Path, tmp_path: Path) -> None:
    with Misbehaving(mode) as server:
        clean(eval_openai(server, tmp_path / "run"), (0,))
    row = json.loads((tmp_path / "run" / "results.jsonl").read_text())
    assert row["success"] is False and row["iterations"] == 2
    trace = (tmp_path / "run" / "traces").glob("*.jsonl")
    assert "malformed server reply" in next(trace).read_text()


# ----------------------------------------------------------------------------- 3. hangs

def test_dripping_server_meets_the_total_deadline(http_env: Path, tmp_path: Path) -> None:
    with Misbehaving("drip") as server:
        text = clean(timed(lambda: eval_openai(server, tmp_path / "run"), 15.0))
    assert "no complete reply within 1.5 s" in text


def test_huge_runs_are_refused_before_allocating(tmp_path: Path) -> None:
    for option in (["--trials", "1000000000"], ["--workers", "100000"]):
        result = timed(lambda: runner.invoke(app, ["eval", "run", "--method", "expert", "--out",
                                                   str(tmp_path / "r"), *option]), 10.0)
        assert "must be within" in clean(result)


# ----------------------------------------------------------------------------- 4. output paths

def test_output_paths_that_are_not_writable_directories(tmp_path: Path) -> None:
    regular = tmp_path / "file"
    regular.write_text("keep")
    for out in (str(regular), "/dev/null", str(regular / "sub"), ""):
        for command in (["eval", "run", "--method", "expert", "--limit", "1", "--out", out],
                        ["design", "1/(s+1)", "--pm", "45", "--ts", "0.1:10", "--backend", "expert", "--out", out],
                        ["evaluate", "1/(s+1)", "--pm", "45", "--ts", "0.1:10", "--omega-l", "1", "--beta-b", "1",
                         "--plot", out]):
            clean(runner.invoke(app, command))
    assert regular.read_text() == "keep"
    assert not list(Path.cwd().glob("bode.png"))


def test_run_directory_never_writes_through_a_symlink(tmp_path: Path) -> None:
    precious = tmp_path / "precious.txt"
    precious.write_text("precious\n")
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.jsonl").symlink_to(precious)
    assert "symlink" in clean(runner.invoke(app, ["eval", "run", "--method", "expert", "--limit", "1", "--types",
                                                  "first_order_stable_fast", "--out", str(run)]))
    assert precious.read_text() == "precious\n"
    (run / "results.jsonl").unlink()
    clean(runner.invoke(app, ["eval", "run", "--method", "expert", "--limit", "1", "--types",
                              "first_order_stable_fast", "--out", str(run), "--quiet"]), (0,))
    (run / "report.md").symlink_to(precious)
    clean(runner.invoke(app, ["eval", "report", str(run)]), (0,))
    assert precious.read_text() == "precious\n" and not (run / "report.md").is_symlink()
    clean(runner.invoke(app, ["eval", "report", str(run), "--out", "/dev/null"]))
    design = tmp_path / "design"
    design.mkdir()
    for name in ("trace.jsonl", "report.md", "bode.png"):
        (design / name).symlink_to(precious)
    clean(runner.invoke(app, ["design", "1/(s+1)", "--pm", "45", "--ts", "0.1:10", "--backend", "expert",
                              "--out", str(design)]), (0,))
    assert precious.read_text() == "precious\n"


# ----------------------------------------------------------------------------- 5. model integrity

def test_tampered_model_with_restored_size_and_mtime_is_refused(isolated_home: Path) -> None:  # noqa: F811
    from controlagent import models

    file = isolated_home / "mine.gguf"
    file.write_bytes(b"GGUF" + os.urandom(4092))
    clean(runner.invoke(app, ["models", "add", "mine", str(file)]), (0,))
    clean(runner.invoke(app, ["models", "verify", "mine"]), (0,))
    info = file.stat()
    data = bytearray(file.read_bytes())
    data[200] ^= 0xFF
    file.write_bytes(bytes(data))
    os.utime(file, ns=(info.st_atime_ns, info.st_mtime_ns))
    with pytest.raises(models.ModelError, match="sha256"):
        models.resolve_model("mine")
    models._hashed_here.clear()  # a fresh process knows nothing either
    with pytest.raises(models.ModelError, match="sha256"):
        models.resolve_model("mine")
    assert "sha256" in clean(runner.invoke(app, ["models", "verify", "mine"]), (1,))
    assert "sha256" in clean(runner.invoke(app, ["eval", "run", "--out", str(isolated_home / "r"), "--model",
                                                 "mine", "--adapter", "none"]))
    assert models.status(models.load_registry().get("mine")) == "present"


def test_model_given_by_path_is_hashed(isolated_home: Path) -> None:  # noqa: F811
    from controlagent import models

    file = isolated_home / "loose.gguf"
    file.write_bytes(b"GGUF" + os.urandom(1020))
    resolved = models.resolve_model(str(file))
    assert resolved.sha256 == models.sha256_file(file)


# ----------------------------------------------------------------------------- 6. the API key

def test_redirect_to_another_host_gets_no_key(http_env: Path, tmp_path: Path) -> None:
    with Misbehaving("echo") as elsewhere, Misbehaving("redirect", location=f"{elsewhere.base_url}/chat/completions") \
            as server:
        clean(eval_openai(server, tmp_path / "run"))
        assert len(server.requests) == 1 and elsewhere.requests == []


def test_echoed_key_is_never_written(http_env: Path, tmp_path: Path) -> None:
    with Misbehaving("echo") as server:
        run = eval_openai(server, tmp_path / "run")
        clean(run, (0,))
        design = runner.invoke(app, ["design", "1/(s+1)", "--pm", "45", "--ts", "0.1:10", "--backend", "openai",
                                     "--base-url", server.base_url, "--api-key-env", KEY_ENV, "--max-iter", "2",
                                     "--out", str(tmp_path / "design"), "--json"])
        clean(design, (0, 1))
    assert all(r.get("Authorization") == f"Bearer {SECRET}" for r in server.requests)
    assert "[redacted]" in (tmp_path / "design" / "trace.jsonl").read_text()
    no_secret_anywhere(tmp_path / "run", tmp_path / "design", texts=(run.output, design.output))
