"""``eval report`` and ``eval compare`` count only the rows a run's manifest asked for.

Rows appended by hand (an unknown task id, another type, a copy under another trial
number) are named in a warning and left out, so the scores are those of the clean run;
run names holding ``|`` or a line break do not break the markdown tables.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from controlagent.cli.app import app

runner = CliRunner()


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "clean"
    result = runner.invoke(app, ["eval", "run", "--method", "expert", "--types", "first_order_stable_fast,"
                                 "second_order_unstable", "--limit", "2", "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    return out


def tables(text: str) -> list[str]:
    """The rows of a report's tables (run, rows counted, every score)."""
    return [line for line in text.splitlines() if line.startswith("|")]


def tamper(run: Path) -> list[dict]:
    """Append stray rows: an unknown id, another type, a copy under trial 1; all of them failures."""
    rows = [json.loads(x) for x in (run / "results.jsonl").read_text().splitlines()]
    first = rows[0]
    stray = [dict(first, id=999, success=False, success_gm=False),
             dict(first, type="first_order_unstable", id=0, success=False, success_gm=False),
             dict(first, trial=1, success=False, success_gm=False)]
    with (run / "results.jsonl").open("a") as fh:
        fh.writelines(json.dumps(r) + "\n" for r in stray)
    return stray


def test_stray_rows_are_named_and_left_out_of_report_and_compare(clean_run: Path, tmp_path: Path) -> None:
    before = runner.invoke(app, ["eval", "report", str(clean_run), "--out", str(tmp_path / "before.md")])
    assert before.exit_code == 0 and "warning" not in before.output, before.output
    run = tmp_path / "clean"
    shutil.copytree(clean_run, run)
    tamper(run)
    after = runner.invoke(app, ["eval", "report", str(run), "--out", str(tmp_path / "after.md")])
    assert after.exit_code == 0 and "Traceback" not in after.output, after.output
    warning = next(line for line in after.output.splitlines() if line.startswith("warning:"))
    assert "3 row(s)" in warning and "first_order_stable_fast/999" in warning and "first_order_unstable/0" in warning
    assert "trial 1" in warning
    text = (tmp_path / "after.md").read_text()
    assert "> warning:" in text
    assert tables(text) == tables((tmp_path / "before.md").read_text())

    compared = runner.invoke(app, ["eval", "compare", str(clean_run), str(run), "--out", str(tmp_path / "c.md")])
    assert compared.exit_code == 0, compared.output
    assert "3 row(s)" in compared.output
    asr = (tmp_path / "c.md").read_text().split("## ASR (%) per task type")[1].split("##")[0]
    overall = next(line for line in asr.splitlines() if line.startswith("| overall"))
    cells = [c.strip() for c in overall.strip("|").split("|")]
    assert cells[1] == cells[2] and cells[3] == "+0.0", overall  # the same score, no difference
    assert "different trial counts" not in compared.output


def test_a_run_begun_before_ids_were_recorded_is_checked_by_type_and_trial(clean_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "old"
    shutil.copytree(clean_run, run)
    manifest = json.loads((run / "manifest.json").read_text())
    del manifest["task_ids"]
    (run / "manifest.json").write_text(json.dumps(manifest))
    tamper(run)
    result = runner.invoke(app, ["eval", "report", str(run), "--out", str(tmp_path / "r.md")])
    assert result.exit_code == 0, result.output
    assert "2 row(s)" in result.output and "/999" not in result.output  # an unknown id cannot be told apart


def test_resuming_keeps_the_ids_of_every_invocation(clean_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "grown"
    shutil.copytree(clean_run, run)
    result = runner.invoke(app, ["eval", "run", "--method", "expert", "--types", "first_order_stable_fast",
                                 "--limit", "3", "--out", str(run), "--quiet"])
    assert result.exit_code == 0, result.output
    ids = json.loads((run / "manifest.json").read_text())["task_ids"]
    assert len(ids["first_order_stable_fast"]) == 3 and len(ids["second_order_unstable"]) == 2
    report = runner.invoke(app, ["eval", "report", str(run), "--out", str(tmp_path / "r.md")])
    assert report.exit_code == 0 and "warning" not in report.output, report.output


UNESCAPED = re.compile(r"(?<!\\)\|")


@pytest.mark.parametrize("name", ["a|b", "two\nlines", "x | y\r\nz|"])
def test_run_names_with_pipes_or_line_breaks_keep_the_tables_whole(clean_run: Path, tmp_path: Path,
                                                                   name: str) -> None:
    run = tmp_path / name
    shutil.copytree(clean_run, run)
    for command in (["eval", "report", str(run), "--out", str(tmp_path / "r.md")],
                    ["eval", "compare", str(clean_run), str(run), "--out", str(tmp_path / "r.md")]):
        result = runner.invoke(app, command)
        assert result.exit_code == 0, result.output
        lines = (tmp_path / "r.md").read_text().splitlines()
        for i, line in enumerate(lines):
            if line.startswith("|---"):  # a table: every row has the header's number of cells
                width = len(UNESCAPED.findall(lines[i - 1]))
                j = i + 1
                while j < len(lines) and lines[j].startswith("|"):
                    assert len(UNESCAPED.findall(lines[j])) == width, lines[j]
                    j += 1
                assert j == len(lines) or not lines[j].strip(), lines[j]  # no row broken over two lines
