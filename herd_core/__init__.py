"""herd: continuous human-to-robot evolution (HERD, CoRL 2022), headless core.

Public API (imported lazily so that ``import herd_core`` stays cheap):

- ``evolution_space(robot)`` → :class:`~herd_core.evolution.EvolutionSpace` (D = 40 sawyer, 42 jaco)
- ``make_env(task, robot, *, alpha=None, seed=None)`` → a gymnasium env with ``set_alpha``
- ``compile_model(task, robot, alpha)`` → the from-scratch ``MjModel`` of F(α)
- ``load_dapg_policy(path)`` → :class:`~herd_core.policy.GaussianMLPPolicy`
- ``evaluate(policy, task, robot, alpha, *, episodes, seed, deterministic=True)``
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the names, for readers and type checkers; imported lazily at run time
    from herd_core.assembly.model import compile_model, evolution_space, export_mjcf
    from herd_core.dapg_pickle import load_dapg_policy
    from herd_core.env import HerdEnv, make_env, register_envs
    from herd_core.evaluation import evaluate
    from herd_core.evolution import EvolutionSpace
    from herd_core.policy import GaussianMLPPolicy

__version__ = "0.1.0"

ROBOTS = ("sawyer", "jaco")
TASKS = ("door", "hammer", "relocate")

_EXPORTS = {
    "evolution_space": "herd_core.assembly.model",
    "compile_model": "herd_core.assembly.model",
    "export_mjcf": "herd_core.assembly.model",
    "make_env": "herd_core.env",
    "HerdEnv": "herd_core.env",
    "register_envs": "herd_core.env",
    "load_dapg_policy": "herd_core.dapg_pickle",
    "GaussianMLPPolicy": "herd_core.policy",
    "evaluate": "herd_core.evaluation",
    "EvolutionSpace": "herd_core.evolution",
}

__all__ = ["ROBOTS", "TASKS", "evolution_space", "compile_model", "export_mjcf", "make_env",
           "HerdEnv", "register_envs", "load_dapg_policy", "GaussianMLPPolicy", "evaluate",
           "EvolutionSpace"]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'herd_core' has no attribute {name!r}")
