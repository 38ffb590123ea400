"""``finetune eval`` as a library: the runs that set an adapter beside its base model, and their comparison.

:func:`eval_plan` names the runs (the bare base model, the adapter, and the protocol's
reference methods without an LLM), all on the same held-out tasks and prompts;
:func:`run_plan` runs each as an ordinary ``eval run`` directory (so rerunning resumes
it) and writes ``compare.md``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence, TextIO

from controlagent.finetune.data import FinetuneError
from controlagent.protocols import get as get_protocol
from controleval.methods import RunConfig, get_method

#: A plan: (run folder name, what that run does), base model and adapter first.
Plan = list[tuple[str, RunConfig]]


def eval_plan(protocol: str, adapter: str | None = None, model: str | None = None, *, reference: str | None = None,
              skip_base: bool = False, max_iter: int | None = None) -> tuple[str, Plan]:
    """``(adapter, plan)``: the adapter compared (default: the registry's for ``protocol``) and its runs.

    ``reference`` is a comma-separated list of methods (default: the protocol's
    :attr:`~controlagent.protocols.Protocol.reference_methods`; empty for none).
    """
    chosen = get_protocol(protocol)
    if reference is None:
        reference = ",".join(chosen.reference_methods)
    if adapter is None:
        from controlagent.catalog.models import load_registry

        adapter = load_registry().shipped_adapter(protocol)
        if adapter is None:
            raise FinetuneError(f"the registry has no shipped {protocol}-protocol adapter; name one with --adapter")
    plan: Plan = []
    loop = dict(max_iter=max_iter, compact=True, protocol=protocol)
    if not skip_base:
        plan.append(("base", RunConfig("controlagent", "llamacpp", model, "none", **loop)))
    plan.append(("adapter", RunConfig("controlagent", "llamacpp", model, adapter, **loop)))
    for m in (x.strip() for x in reference.split(",")):
        if m:
            plan.append((m, RunConfig(m, protocol=protocol if protocol in get_method(m).protocols else None)))
    return adapter, plan


def run_plan(plan: Plan, tasks: str, out: Path, *, types: Sequence[str] | None = None, limit: int | None = None,
             workers: int = 1, command: Sequence[str] = (), progress: TextIO | None = None) -> str:
    """Run every run of ``plan`` under ``out`` (``== NAME`` lines and progress bars to ``progress``).

    Returns the markdown comparison, also written to ``out/compare.md``.
    """
    from controleval.compare import compare
    from controleval.runner import load_task_set, run

    task_set = load_task_set(tasks)
    for name, config in plan:
        config.check()
        if progress is not None:
            print(f"== {name}", file=progress)
        run(task_set, config, out / name, types=types, limit=limit, workers=workers, command=list(command),
            progress=progress)
    text = compare([out / name for name, _ in plan], paper=("ControlAgent",))
    (out / "compare.md").write_text(text, encoding="utf-8")
    return text
