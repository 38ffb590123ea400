"""`controlagent eval compare`: N runs side by side, the bar chart, protocol labels, warnings."""


from __future__ import annotations

import json
import shutil
import statistics
from collections import defaultdict
from pathlib import Path

import pytest
from llm_fixtures import KEY_ENV, LlamaServer
from typer.testing import CliRunner

from controleval.cli import eval_app
from controleval.compare import SHORT, compare, differences
from controleval.generate import generate
from controleval.report import write_report
from controleval.rundata import load_run, method_protocol, run_protocol
from controleval.tasks import save_tasks

runner = CliRunner()
TYPES = "first_order_stable_fast,second_order_unstable"


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """expert (1 trial) and pidtune (2 trials) on the same 2 tasks of two types, plus odd ones out."""
    root = tmp_path_factory.mktemp("cmp")
    save_tasks(generate(0, n=3), root / "tasks")
    save_tasks(generate(7, n=3), root / "tasks7")
    common = ["--types", TYPES, "--quiet"]
    for name, args in {"expert": ["--method", "expert", "--limit", "2"],
                       "pidtune": ["--method", "pidtune", "--limit", "2", "--trials", "2"],
                       "expert-1": ["--method", "expert", "--limit", "1"],
                       "expert-all": ["--method", "expert", "--limit", "2", "--types", "first_order_stable_fast"],
                       "expert-7": ["--method", "expert", "--limit", "2", "--tasks", str(root / "tasks7")]}.items():
        tasks = [] if "--tasks" in args else ["--tasks", str(root / "tasks")]
        res = runner.invoke(eval_app, ["run", *tasks, *common, *args, "--out", str(root / name)])
        assert res.exit_code == 0, res.output
    return root


def _table(text: str, heading: str) -> dict[str, list[str]]:
    """A markdown table under ``heading``: first cell -> the other cells."""
    block = text.split(heading, 1)[1].split("\n## ", 1)[0]
    rows = [line.strip("|").split("|") for line in block.splitlines() if line.startswith("| ")]
    return {cells[0].strip(): [c.strip() for c in cells[1:]] for cells in rows[1:]}


def _rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "results.jsonl").read_text().splitlines()]


def _asr(rows: list[dict], ok) -> float:
    """Mean over trials of the share of rows with ``ok(row)``, in % (computed here from scratch)."""
    by_trial = defaultdict(list)
    for r in rows:
        by_trial[r["trial"]].append(bool(ok(r)))
    return statistics.fmean(sum(v) / len(v) for v in by_trial.values()) * 100


def test_protocol_of_runs_made_before_the_manifest_key() -> None:
    assert [method_protocol(m) for m in ("controlagent", "expert", "no-iteration", "no-feedback")] == ["assisted"] * 4
    assert [method_protocol(m) for m in ("no-table", "no-python", "zero-shot", "few-shot-cot")] == ["paper"] * 4
    assert method_protocol("pidtune") == "none" and method_protocol("what") == "unknown"
    assert run_protocol({"method": "controlagent", "protocol": "paper"}) == "paper"  # the manifest's key wins

    class Tagged:
        def __init__(self, protocol: str) -> None:
            self.protocol = protocol

    assert run_protocol({"method": "controlagent"}, [Tagged("paper")] * 2) == "paper"  # else the rows' key
    assert run_protocol({"method": "controlagent"}, [Tagged("paper"), Tagged("assisted")]) == "mixed"


def test_compare_numbers_are_the_rows(runs: Path) -> None:
    res = runner.invoke(eval_app, ["compare", str(runs / "expert"), str(runs / "pidtune"),
                                   "--out", str(runs / "out" / "cmp.md")])
    assert res.exit_code == 0, res.output
    text = (runs / "out" / "cmp.md").read_text()
    assert text in res.stdout and (runs / "out" / "cmp.png").stat().st_size > 10_000
    assert "![ASR per task type](cmp.png)" in text
    asr = _table(text, "## ASR (%) per task type")
    first = _table(text, "## First-design success (%)")
    agsr = _table(text, "## AgSR (%)")
    tokens = _table(text, "## Tokens per task")
    seconds = _table(text, "## Seconds per task")
    summary = _table(text, "# ControlEval comparison")
    for col, name in enumerate(("expert", "pidtune")):
        rows = _rows(runs / name)
        for t in [*TYPES.split(","), None]:
            group = [r for r in rows if t is None or r["type"] == t]
            key = "overall" if t is None else SHORT[t]
            assert asr[key][col] == f"{_asr(group, lambda r: r['success']):.1f}"
            assert first[key][col] == f"{_asr(group, lambda r: r['success'] and r['iterations'] == 1):.1f}"
            solved = {(r["type"], r["id"]) for r in group if r["success"]}
            assert agsr[key][col] == f"{len(solved) / len({(r['type'], r['id']) for r in group}) * 100:.1f}"
            assert seconds[key][col] == f"{statistics.fmean(r['seconds'] for r in group):.2f}"
            assert tokens[key][col] == "0"  # neither uses a language model
        assert summary[name][1] == ("assisted" if name == "expert" else "none")
        assert summary[name][8] == f"{_asr(rows, lambda r: r['success']):.1f}"
    # pidtune has no LLM: the paper's PIDtune row may stand beside it, the GPT-4o LLM rows may not
    assert "paper: PIDtune" in text and "paper: ControlAgent" not in text
    diff = float(asr["overall"][3])
    assert diff == pytest.approx(float(asr["overall"][1]) - float(asr["overall"][0]), abs=0.11)


def test_compare_takes_any_number_of_runs_and_warns_once_per_difference(runs: Path) -> None:
    dirs = [runs / n for n in ("expert", "pidtune", "expert-1", "expert-all", "expert-7")]
    res = runner.invoke(eval_app, ["compare", *map(str, dirs), "--out", str(runs / "five" / "c.md")])
    assert res.exit_code == 0, res.output
    warnings = [line for line in res.stderr.splitlines() if line.startswith("warning: ")]
    topics = ["task sets", "task types", "limits", "trial counts"]
    assert [next(t for t in topics if f"different {t}:" in w) for w in warnings] == topics, warnings
    assert "expert-7 /" in warnings[0] and "expert-all 1 type(s) (only 1st stb fast)" in warnings[1]
    assert "expert-1 --limit 1 (1 per type)" in warnings[2] and "expert --limit 2 (2 per type)" in warnings[2]
    header = next(line for line in res.stdout.splitlines() if line.startswith("| type |"))
    assert header.count("[assisted]") == 4 and header.count("[none]") == 1 and header.count("Δ ") == 4
    assert all(f"> warning: {w.removeprefix('warning: ')}" in res.stdout for w in warnings)
    assert (runs / "five" / "c.png").is_file()
    # the same runs, twice: nothing to warn about
    assert differences([load_run(runs / "expert"), load_run(runs / "expert")]) == []


def _as_protocol(src: Path, dst: Path, protocol: str) -> Path:
    """A copy of a run whose manifest records ``protocol`` (as runs made with --protocol will)."""
    shutil.copytree(src, dst)
    manifest = json.loads((dst / "manifest.json").read_text())
    (dst / "manifest.json").write_text(json.dumps({**manifest, "protocol": protocol}))
    return dst


def test_paper_rows_only_beside_paper_runs(runs: Path, tmp_path: Path) -> None:
    paper = _as_protocol(runs / "expert", tmp_path / "as-paper", "paper")
    text = compare([runs / "expert", paper], paper=("ControlAgent",))
    assert "| type | expert [assisted] | as-paper [paper] | paper: ControlAgent | Δ as-paper |" in text
    assert "> warning: the runs used different protocols: expert assisted, as-paper paper" in text
    alone = compare([runs / "expert", runs / "expert-1"], paper=("ControlAgent",))
    assert "paper: ControlAgent" not in alone and "(ControlAgent) are left out" in alone
    report = write_report([paper], tmp_path / "rep.md").read_text()
    assert "| paper: ControlAgent [paper] | 100.0 |" in report and "| as-paper: expert [paper] |" in report
    report = write_report([runs / "expert"], tmp_path / "rep2.md").read_text()
    assert "paper: " not in report.replace("paper protocol", "") and "are left out" in report


@pytest.mark.llm
def test_compare_two_protocols_over_a_real_llama_cpp_server(llama_server: LlamaServer, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The README recipe: the same tasks through an OpenAI-compatible endpoint, both protocols, then compare."""
    monkeypatch.setenv(KEY_ENV, llama_server.secret)
    save_tasks(generate(0, n=2), tmp_path / "tasks")
    endpoint = ["--backend", "openai", "--base-url", llama_server.base_url, "--model", "smollm2",
                "--api-key-env", KEY_ENV, "--tasks", str(tmp_path / "tasks"), "--types", "first_order_stable_fast",
                "--limit", "2", "--max-iter", "2", "--max-tokens", "96", "--compact", "--quiet"]
    for name in ("assisted", "paper"):
        res = runner.invoke(eval_app, ["run", "--method", "controlagent", "--protocol", name, *endpoint,
                                       "--out", str(tmp_path / name)])
        assert res.exit_code == 0, res.output
    res = runner.invoke(eval_app, ["compare", str(tmp_path / "assisted"), str(tmp_path / "paper")])
    assert res.exit_code == 0, res.output
    text = (tmp_path / "assisted" / "compare.md").read_text()
    assert (tmp_path / "assisted" / "compare.png").stat().st_size > 10_000
    assert "protocols" in res.stderr and "task sets" not in res.stderr  # same tasks, other protocol
    asr, tokens = _table(text, "## ASR (%) per task type"), _table(text, "## Tokens per task")
    iterations = _table(text, "## Mean iterations of successful runs")
    assert "paper: ControlAgent" in text  # beside the paper-protocol run
    for col, name in enumerate(("assisted", "paper")):
        rows = _rows(tmp_path / name)
        assert len(rows) == 2 and all(r["tokens"]["prompt"] > 50 for r in rows)
        assert asr["overall"][col] == f"{_asr(rows, lambda r: r['success']):.1f}"
        total = statistics.fmean(r["tokens"]["prompt"] + r["tokens"]["completion"] for r in rows)
        assert tokens["overall"][col] == f"{total:.0f}"
        won = [r["iterations"] for r in rows if r["success"]]
        assert iterations["overall"][col] == (f"{statistics.fmean(won):.2f}" if won else "-")
        assert json.loads((tmp_path / name / "manifest.json").read_text())["backend"] == "openai"
