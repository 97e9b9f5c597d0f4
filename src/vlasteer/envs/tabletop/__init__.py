"""The built-in tabletop benchmark: a vectorised 2-D table with a gripper, tasks, conditions and an expert.

    from vlasteer.envs.tabletop import TabletopEnv, TabletopConfig, TASKS, CONDITIONS, get_task
    env = TabletopEnv(num_envs=8, config=TabletopConfig(image_size=64))

See ``docs/tabletop.md`` for the world, the tasks and the conditions.
"""

from vlasteer.envs.tabletop.conditions import CONDITIONS
from vlasteer.envs.tabletop.conditions import Condition
from vlasteer.envs.tabletop.conditions import get_condition
from vlasteer.envs.tabletop.demos import collect_demos
from vlasteer.envs.tabletop.env import ACTION_DIM
from vlasteer.envs.tabletop.env import CONTROL_HZ
from vlasteer.envs.tabletop.env import STATE_DIM
from vlasteer.envs.tabletop.env import InvalidActionError
from vlasteer.envs.tabletop.env import TabletopConfig
from vlasteer.envs.tabletop.env import TabletopEnv
from vlasteer.envs.tabletop.expert import ScriptedExpert
from vlasteer.envs.tabletop.task_types import Task
from vlasteer.envs.tabletop.tasks import COMPOSE_TASKS
from vlasteer.envs.tabletop.tasks import PERTURBATIONS
from vlasteer.envs.tabletop.tasks import TASKS
from vlasteer.envs.tabletop.tasks import TRAIN_TASKS
from vlasteer.envs.tabletop.tasks import get_task

__all__ = [
    "ACTION_DIM",
    "COMPOSE_TASKS",
    "CONDITIONS",
    "CONTROL_HZ",
    "PERTURBATIONS",
    "STATE_DIM",
    "TASKS",
    "TRAIN_TASKS",
    "Condition",
    "InvalidActionError",
    "ScriptedExpert",
    "TabletopConfig",
    "TabletopEnv",
    "Task",
    "collect_demos",
    "get_condition",
    "get_task",
]
