"""controlagent: offline controller design by LLM agents with a Python computation agent.

The public API, for use from Python and notebooks::

    >>> import controlagent as ca
    >>> d = ca.design("19.95/(s+0.3897)", pm=71.54, ts=(0.005, 3.726), backend="expert")
    >>> d.success
    True
    >>> ca.evaluate("19.95/(s+0.3897)", d.controller, d.requirements).success
    True

:func:`design` runs the agent loop (an :class:`Agent` keeps a model loaded for many
designs; :func:`design` keeps its own until :func:`close`), :func:`evaluate` measures one controller,
:func:`loop_shaping` builds the controller family the agents tune, and
:class:`Plant`, :class:`Controller` and :class:`Requirements` are the values they use.
Plants may be text, ``(num, den[, delay])``, python-control or scipy systems; results
convert back with ``.to_control()`` and ``.to_scipy()``. The notes behind the code are
in the repository's ``docs/`` folder. Importing the package changes nothing in the
process (BLAS threads, warnings, environment, matplotlib backend).
"""

from controlagent.api import Evaluation, design, evaluate
from controlagent.errors import ControlAgentError, ControllerError, PlantError, RequirementsError
from controlagent.control.loopshape import Controller, as_controller, loop_shaping
from controlagent.outcome import Design
from controlagent.control.plant import Plant, as_plant, parse_plant
from controlagent.protocols import NAMES as PROTOCOLS
from controlagent.control.requirements import Requirements, requirements
from controlagent.session import Agent, close

__version__ = "0.1.0"

__all__ = [
    "PROTOCOLS",
    "Agent",
    "ControlAgentError",
    "Controller",
    "ControllerError",
    "Design",
    "Evaluation",
    "Plant",
    "PlantError",
    "Requirements",
    "RequirementsError",
    "__version__",
    "as_controller",
    "as_plant",
    "close",
    "design",
    "evaluate",
    "loop_shaping",
    "parse_plant",
    "requirements",
]

