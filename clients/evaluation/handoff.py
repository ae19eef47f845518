"""Who brings the robot to the dense policy in an evaluation episode (``homer eval --handoff``).

``policy``: the agent's own keyposes, as deployed. ``expert``: the task's scripted expert, drawing
as the collector does (``default_rng([seed, EXPERT_STREAM])``) and in the checkpoints' control
form (its decoupled form for base + arm ones), drives the scene up to the first step its plan
marks dense; the agent's dense policy goes on from there. The expert's hand-off is where every
demonstration's dense segment started, so this measures the dense policy alone, apart from the
keypose policy's errors.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from homer.clients.sim.collect import EXPERT_STREAM
from homer.clients.sim.expert import DENSE, expert_plan
from homer.clients.sim.expert_decoupled import decoupled_plan

Handoff = Literal["policy", "expert"]


def expert_to_dense(
    env: Any,
    obs: dict,
    seed: int,
    decoupled: bool,
    step_cap: int,
    on_step: Callable[[dict, int], None] | None = None,
) -> tuple[dict, int, bool, bool]:
    """Step ``env`` from ``obs`` (just reset with ``seed``) with the task's expert until its plan's
    first dense action, which it does not take. ``on_step(obs, step)`` sees each observation the
    expert acts on (a video's frames). Returns the observation there, the steps taken, whether the
    task succeeded, and whether the episode already ended (success, the task's end, or
    ``step_cap`` steps)."""
    plan = (decoupled_plan if decoupled else expert_plan)(env, obs, np.random.default_rng([seed, EXPERT_STREAM]))
    steps = 0
    try:
        planned = next(plan)
        while planned.mode != DENSE:
            if steps >= step_cap:
                return obs, steps, False, True
            if on_step is not None:
                on_step(obs, steps)
            if decoupled:
                action = {"base_target": planned.base_target, "ee_target_base": planned.ee_target_base}
            else:
                action = {"ee_target_world": planned.ee_target_world}
            obs, success, done, _ = env.step({**action, "gripper": float(planned.gripper)})
            steps += 1
            if success or done:
                return obs, steps, bool(success), True
            planned = plan.send(obs)
    except StopIteration:  # a plan without a dense step: nothing to hand over
        raise ValueError(f"--handoff expert: the {env.task.name} expert's plan has no dense step") from None
    finally:
        plan.close()
    return obs, steps, False, False
