"""How often the embedded model's routing answer agrees with the computed plant class.

Asks the central agent's routing prompt (``controlagent.agents.router``) of the embedded
SmolLM2-135M with each shipped adapter on the first ``--per-type`` builtin ControlEval
tasks of every type (seed 0, greedy), and prints the agreement with the class computed
from the poles, order and delay, and the (computed, answered) pairs. This is why
``ca.design`` routes the embedded model by computation unless ``route="llm"``.

Run: ``python bench/route_agreement.py [--per-type 2]``. It writes nothing.
"""

from __future__ import annotations

import argparse
import collections

from controlagent.agents.router import route
from controlagent.llm.factory import make_backend
from controleval.runner import load_task_set

ADAPTERS = ("controlagent-paper-smollm2-135m-v12", "controlagent-smollm2-135m")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--per-type", type=int, default=2)
    args = parser.parse_args()
    tasks = [t for ts in load_task_set("builtin").tasks.values() for t in ts[: args.per_type]]
    for adapter in ADAPTERS:
        backend = make_backend("llamacpp", adapter=adapter)
        pairs: collections.Counter[tuple[int, int | None]] = collections.Counter()
        for t in tasks:
            r = route(t.plant, t.requirements, backend, seed=0)
            pairs[(r.computed_agent, r.llm_agent)] += 1
        backend.close()
        agree = sum(n for (c, a), n in pairs.items() if c == a)
        print(f"{adapter}: agrees with the computed class on {agree} of {len(tasks)} tasks "
              f"({100 * agree / len(tasks):.0f}%)")
        print("  (computed, answered): " + ", ".join(f"{k}: {n}" for k, n in sorted(pairs.items(), key=str)))


if __name__ == "__main__":
    main()
