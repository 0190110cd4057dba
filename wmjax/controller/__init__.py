"""C's training (design §4): A2C on world-model features in real envs, and distillation from C*.

By level, each importing only those above it in this list:
- `wmjax.controller.a2c`: the containers, the builders of C, its optimizer and initial state,
  pure helpers (the losses are in `wmjax.models.losses`).
- `wmjax.controller.programs`: the jitted factories and `ControllerTrainer`, which holds every
  compiled program of a run (built once by `make_controller_trainer`).
- `wmjax.controller.loop`: the host env loop (`train_controller`, one exposure) and the
  random-policy baseline.

design §4's reward metric, `median_reward_windows`, is in `wmjax.controller.reward`.
"""

from wmjax.controller.a2c import (
    A2CBatch,
    A2CRollout,
    ActorCarry,
    ActOutputs,
    ControllerPenalty,
    ControllerState,
    DistillBatch,
    EpisodeLog,
    distill_pool,
    env_seeds,
    init_controller_state,
    make_controller,
    make_controller_optimizer,
)
from wmjax.controller.loop import random_policy_episodes, train_controller
from wmjax.controller.programs import (
    ControllerTrainer,
    make_a2c_step,
    make_act_fn,
    make_controller_trainer,
    make_distill_step,
    make_policy_fn,
)

__all__ = [
    "A2CBatch",
    "A2CRollout",
    "ActOutputs",
    "ControllerPenalty",
    "ActorCarry",
    "ControllerState",
    "ControllerTrainer",
    "DistillBatch",
    "EpisodeLog",
    "distill_pool",
    "env_seeds",
    "init_controller_state",
    "make_a2c_step",
    "make_act_fn",
    "make_controller",
    "make_controller_optimizer",
    "make_controller_trainer",
    "make_distill_step",
    "make_policy_fn",
    "random_policy_episodes",
    "train_controller",
]
