"""controlagent: offline controller design by LLM agents with a Python computation agent.

The control math lives in small pure modules: :mod:`controlagent.plant` (parsing and
classification), :mod:`controlagent.loopshape` (the controller family),
:mod:`controlagent.analysis` (the evaluator) and :mod:`controlagent.requirements`.
"""

__version__ = "0.1.0"
