"""The shipped 500 ControlEval tasks: reproducible, feasible, and in the authors' layout."""

from importlib import resources
from pathlib import Path

from controlagent.control.evaluator import measure
from controlagent.control.loopshape import loop_shaping
from controlagent.control.requirements import assess
from controleval.generate import generate
from controleval.tasks import dumps_tasks, load_tasks

DATA = Path(str(resources.files("controleval").joinpath("data")))


def test_shipped_set_has_ten_files_of_fifty():
    tasks = load_tasks(DATA)
    assert len(tasks) == 10 and all(len(v) == 50 for v in tasks.values())


def test_parametric_files_are_the_generator_output_bit_for_bit():
    fresh = generate(0)
    for name, items in fresh.items():
        assert (DATA / f"{name}_data.json").read_text() == dumps_tasks(items), name


def test_every_higher_order_task_is_proven_feasible_by_its_witness():
    tasks = load_tasks(DATA)["higher_order"]
    kinds = [t.metadata.split(":")[0] for t in tasks]
    assert kinds.count("stable") == 25 and kinds.count("unstable") == 25
    assert all(t.plant.order >= 3 for t in tasks)
    assert sum(not t.plant.is_stable for t in tasks) == 25
    for t in tasks:
        perf = measure(t.plant, loop_shaping(t.plant, *t.witness))
        assert assess(perf, t.requirements).success, t.metadata
