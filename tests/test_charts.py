"""The pictures of `eval compare` and `eval report`: readable with many runs, honest about references and spikes."""

from __future__ import annotations

from pathlib import Path

import pytest
from matplotlib.ticker import MaxNLocator
from typer.testing import CliRunner

from controleval.charts import asr_chart, budget_chart, errors_chart, merged, spike_cap
from controleval.cli import eval_app
from controleval.compare import _paper_reference, chart_title, plot_asr
from controleval.generate import generate
from controleval.report import plot_budget, plot_errors
from controleval.rundata import load_run
from controleval.tasks import save_tasks

runner = CliRunner()
TYPES = "first_order_stable_fast,second_order_stable_moderate,first_order_unstable"
RUNS = {"expert-assisted": ["--method", "expert", "--protocol", "assisted"],
        "expert-paper": ["--method", "expert", "--protocol", "paper"],
        "stepwise": ["--method", "stepwise"],
        "hand-rule": ["--method", "hand-rule"],
        "pidtune": ["--method", "pidtune", "--trials", "2"],
        "hand-rule-k2": ["--method", "hand-rule", "--max-iter", "2"]}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("charts")
    save_tasks(generate(0, n=3), root / "tasks")
    for name, args in RUNS.items():
        res = runner.invoke(eval_app, ["run", "--tasks", str(root / "tasks"), "--types", TYPES, "--limit", "3",
                                       "--quiet", *args, "--out", str(root / name)])
        assert res.exit_code == 0, res.output
    return [root / name for name in RUNS]


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def test_compare_chart_stays_readable_with_six_runs(runs, tmp_path):
    data = [load_run(p) for p in runs]
    path = plot_asr(data, tmp_path / "six.png")
    width, height = _png_size(path)
    assert width == 1100 and 440 <= height <= 1600, (width, height)  # not a 2288x528 strip
    title = chart_title(data)
    assert title == "ControlEval ASR per task type: 9 tasks x 1-2 trials, 6 runs"


def test_gpt4o_marks_stand_only_beside_paper_protocol_runs(runs):
    data = {p.name: load_run(p) for p in runs}
    assert _paper_reference(data["expert-assisted"]) is None and _paper_reference(data["pidtune"]) is None
    ref = _paper_reference(data["stepwise"])
    assert ref is not None and len(ref) == 11  # the ten types and the overall
    groups = ["a", "b"]
    bars = [{"label": "assisted", "values": [100.0, 50.0], "reference": None},
            {"label": "paper", "values": [90.0, 80.0], "reference": [97.0, None]}]
    fig = asr_chart(groups, groups, bars, "t")
    marks = [line for line in fig.axes[0].get_lines() if line.get_color() == "black"]
    assert len(marks) == 1 and list(marks[0].get_xdata()) == [97.0, 97.0]
    assert "GPT-4o (paper)" in [t.get_text() for t in fig.legends[0].get_texts()]
    none = asr_chart(groups, groups, [bars[0]], "t")
    assert not [line for line in none.axes[0].get_lines() if line.get_color() == "black"]


def test_report_plots_have_integer_ticks_labelled_axes_and_merged_lines(runs):
    run = load_run(runs[3])  # hand-rule: several iterations, uneven errors
    from controleval import metrics

    curves = metrics.error_curves(run.path)
    fig = errors_chart(run.tagged, curves)
    for ax in fig.axes:
        assert isinstance(ax.xaxis.get_major_locator(), MaxNLocator) and ax.get_ylabel() and ax.get_xlabel()
        fig.canvas.draw()
        ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
        assert ticks and all(float(t).is_integer() for t in ticks)
    budget = budget_chart(run.tagged, metrics.budget_curves(run.rows), "overall")
    assert budget.axes[0].get_ylabel() == "ASR within k iterations (%)"
    assert plot_errors(run, runs[0].parent / "e.png").stat().st_size > 10_000
    assert plot_budget(run, runs[0].parent / "b.png").stat().st_size > 10_000


def test_a_spike_is_clipped_and_named_in_a_note():
    curves = {"a": {"settling_time_error": [3000.0, 10.0, 0.0], "phase_margin_error": [0.0, 0.0, 0.0]},
              "b": {"settling_time_error": [40.0, 20.0, 5.0], "phase_margin_error": [0.0, 0.0, 0.0]},
              "c": {"settling_time_error": [30.0, 15.0, 0.0], "phase_margin_error": [0.0, 0.0, 0.0]}}
    fig = errors_chart("run", curves)
    ax = fig.axes[0]
    assert ax.get_ylim()[1] < 500  # the 3000% spike does not flatten the rest
    note = " ".join(t.get_text() for t in fig.texts)
    assert "a reaches 3000% at iteration 1" in note
    assert "3000%" in " ".join(t.get_text() for t in ax.texts)
    # the three phase-margin series are all zero: one line, all three names in its legend entry
    assert [t.get_text() for t in fig.axes[1].get_legend().get_texts()] == ["a = b = c"]


def test_merging_and_spike_rules():
    assert merged({"x": [(1, 1.0)], "y": [(1, 1.0)]}) == [(["x", "y"], [(1, 1.0)])]
    assert spike_cap([1, 2, 3, 90]) is None and spike_cap([1, 2, 3, 900]) == 10.0


def test_charts_are_figures_without_pyplot():
    import subprocess
    import sys

    code = ("import sys\nfrom controleval.charts import asr_chart, errors_chart\n"
            "asr_chart(['a'], ['a'], [{'label': 'r', 'values': [1.0], 'reference': None}], 't')\n"
            "errors_chart('r', {'a': {'settling_time_error': [1.0], 'phase_margin_error': [0.0]}})\n"
            "print('matplotlib.pyplot' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr
