"""``finetune data`` on traces it cannot trust: malformed records named, edited answers not kept.

The traces are a real teacher run's; the defects are made by hand the way a broken copy
or an edit after the run would make them. A malformed trace is skipped with a warning
naming its file and line (``--strict``: the build stops, exit 2); an iteration whose
answer text no longer gives the design the trace measured is never a training target.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from controlagent.cli.app import app
from controlagent.finetune.data import run_teacher, trajectory_from_trace
from controlagent.finetune.traces import TraceDefect, read_records

runner = CliRunner()


@pytest.fixture(scope="module")
def teacher_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("datasets")
    (run_dir,) = run_teacher([1239], tmp_path_factory.mktemp("teacher"), types=["first_order_stable_fast"],
                             limit=5, perturb=0, progress=False)
    return run_dir


def lines(path: Path) -> list[str]:
    return path.read_text().splitlines(keepends=True)


@pytest.mark.parametrize("edit, why", [
    (lambda r: {k: v for k, v in r.items() if k != "kind"}, "no 'kind'"),
    (lambda r: {**r, "kind": "iterate"}, "unknown kind"),
    (lambda r: {**r, "messages": "hello"}, "'messages' is not a list"),
    (lambda r: {**r, "agent": "one"}, "'agent' is not a whole number"),
    (lambda r: {**r, "raw_answer": 42}, "'raw_answer' is a int"),
    (lambda r: [r], "a JSON list, not an object"),
])
def test_a_malformed_record_is_named_by_file_and_line(teacher_run: Path, tmp_path: Path, edit, why: str) -> None:
    source = sorted((teacher_run / "traces").glob("*.jsonl"))[0]
    text = lines(source)
    number = next(i for i, line in enumerate(text, 1) if json.loads(line)["kind"] == "iteration")
    text[number - 1] = json.dumps(edit(json.loads(text[number - 1]))) + "\n"
    broken = tmp_path / "broken.jsonl"
    broken.write_text("".join(text))
    with pytest.raises(TraceDefect, match=f"{broken}:{number}: {why}"):
        read_records(broken)


@pytest.mark.parametrize("raw, why", [(b"{not json\n", "not a JSON record"), (b"\xff\xfe\n", "not UTF-8 text"),
                                      (b'{"trace_version": 2, "kind": "task"}\n', "trace_version 2")])
def test_lines_that_are_no_records_are_named(tmp_path: Path, raw: bytes, why: str) -> None:
    path = tmp_path / "t.jsonl"
    path.write_bytes(b'{"trace_version": 1, "kind": "task"}\n' + raw + b'{"trace_version": 1, "kind": "fin')
    with pytest.raises(TraceDefect, match=f"{path}:2: {why}"):
        read_records(path)
    path.write_bytes(b'{"trace_version": 1, "kind": "task"}\n{"trace_version": 1, "kind": "fin')  # a torn last line
    assert [r["kind"] for r in read_records(path)] == ["task"]


def test_data_skips_a_malformed_trace_with_a_warning_or_stops_with_strict(teacher_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(teacher_run, run)
    traces = sorted((run / "traces").glob("*.jsonl"))
    text = lines(traces[0])
    record = json.loads(text[1])
    del record["kind"]
    text[1] = json.dumps(record) + "\n"
    traces[0].write_text("".join(text))

    result = runner.invoke(app, ["finetune", "data", str(run), "--out", str(tmp_path / "d"), "--validation", "0"])
    assert result.exit_code == 0 and "Traceback" not in result.output, result.output
    assert f"warning: {traces[0]}:2: no 'kind'; this trace is skipped" in result.output
    stats = json.loads((tmp_path / "d" / "stats.json").read_text())
    assert stats["skipped_traces"] == [f"{traces[0]}:2: no 'kind'"]
    assert stats["trajectories"]["finished"] == len(traces) - 1

    strict = runner.invoke(app, ["finetune", "data", str(run), "--out", str(tmp_path / "s"), "--strict"])
    assert strict.exit_code == 2 and strict.output.count("\n") == 1, strict.output
    assert strict.output.startswith(f"error: {traces[0]}:2: no 'kind'") and not (tmp_path / "s").exists()


def forge(path: Path, change: dict) -> str:
    """Rewrite the first iteration's answer text after the run (``change``: keys of its JSON); the new text."""
    text = lines(path)
    i = next(i for i, line in enumerate(text) if json.loads(line)["kind"] == "iteration")
    record = json.loads(text[i])
    answer = {**json.loads(record["raw_answer"]), **change}
    record["raw_answer"] = json.dumps(answer)
    text[i] = json.dumps(record) + "\n"
    path.write_text("".join(text))
    return record["raw_answer"]


def test_an_answer_edited_after_the_run_is_not_a_training_target(teacher_run: Path, tmp_path: Path) -> None:
    from controlagent.finetune.data import build_dataset

    run = tmp_path / "run"
    shutil.copytree(teacher_run, run)
    traces = sorted((run / "traces").glob("*.jsonl"))
    clean = [len(trajectory_from_trace(p).examples) for p in traces]
    assert all(n >= 1 for n in clean)
    first = json.loads(next(line for line in lines(traces[0]) if '"iteration"' in line))["parameter"]
    forged = [forge(traces[0], {"parameter": [first[0] * 3, *first[1:]]}),  # other knobs than were measured
              forge(traces[1], {"parameter": "x"})]  # no knobs at all
    # the knobs and the trace's parameter both edited: the measured controller still tells
    record_lines = lines(traces[2])
    i = next(i for i, line in enumerate(record_lines) if json.loads(line)["kind"] == "iteration")
    record = json.loads(record_lines[i])
    knobs = [record["parameter"][0] * 3, *record["parameter"][1:]]
    record.update(raw_answer=json.dumps({**json.loads(record["raw_answer"]), "parameter": knobs}), parameter=knobs)
    record_lines[i] = json.dumps(record) + "\n"
    traces[2].write_text("".join(record_lines))
    forged.append(record["raw_answer"])

    assert [len(trajectory_from_trace(p).examples) for p in traces] == [n - 1 for n in clean[:3]] + clean[3:]
    stats = build_dataset([run], tmp_path / "d", validation=0.0)
    import datasets

    answers = {row["messages"][-1]["content"] for row in datasets.load_from_disk(str(tmp_path / "d"))["train"]}
    assert answers and not answers & set(forged) and stats["all"]["examples"] == sum(clean) - 3


def test_data_replaces_only_its_own_older_build_and_only_with_force(teacher_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "d"
    out.mkdir()
    (out / "notes.txt").write_text("a user's notes")
    (out / "stats.json").write_text("a user's stats")
    refused = runner.invoke(app, ["finetune", "data", str(teacher_run), "--out", str(out), "--force"])
    assert refused.exit_code == 2 and refused.output.count("\n") == 1 and "notes.txt" in refused.output
    assert (out / "stats.json").read_text() == "a user's stats" and sorted(p.name for p in out.iterdir()) == \
        ["notes.txt", "stats.json"]
    (out / "notes.txt").unlink()
    (out / "stats.json").unlink()
    assert runner.invoke(app, ["finetune", "data", str(teacher_run), "--out", str(out)]).exit_code == 0  # empty: fine
    first = (out / "stats.json").read_text()
    again = runner.invoke(app, ["finetune", "data", str(teacher_run), "--out", str(out), "--seed", "4"])
    assert again.exit_code == 2 and "add --force" in again.output and (out / "stats.json").read_text() == first
    forced = runner.invoke(app, ["finetune", "data", str(teacher_run), "--out", str(out), "--seed", "4", "--force"])
    assert forced.exit_code == 0 and json.loads((out / "stats.json").read_text())["seed"] == 4, forced.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]  # no temporary folder left beside it


def test_data_into_a_dangling_link_is_refused_with_a_sentence(teacher_run: Path, tmp_path: Path) -> None:
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    for out in (tmp_path / "dangling", tmp_path / "dangling" / "d"):
        result = runner.invoke(app, ["finetune", "data", str(teacher_run), "--out", str(out)])
        assert result.exit_code == 2 and "symbolic link" in result.output and "File exists" not in result.output
    assert not (tmp_path / "nowhere").exists()


def test_a_coefficient_answer_is_confirmed_by_the_controller_the_loop_read_from_it() -> None:
    from controlagent.finetune.traces import unconfirmed
    from controlagent.control.loopshape import Controller

    measured = Controller.from_coeffs([0.0, 2.0, 1.0], [1.0, 0.0]).to_dict()  # the loop trims the leading zero
    record = {"kind": "iteration", "agent": 1, "parameter": [], "controller": measured,
              "raw_answer": json.dumps({"design": "PI", "num": [0.0, 2.0, 1.0], "den": [1.0, 0.0]})}
    assert unconfirmed(record, None) is None
    edited = {**record, "raw_answer": json.dumps({"design": "PI", "num": [4.0, 1.0], "den": [1.0, 0.0]})}
    assert unconfirmed(edited, None) == "its coefficients are not the controller the trace measured"
    assert unconfirmed({**record, "raw_answer": "not json"}, None) == "its answer text is not a JSON object"
