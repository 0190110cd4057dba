"""The continual-learning loop (design §5, §6), by level:

- `plan`: what each member does in an epoch, from the schedules alone (no JAX);
- `methods`: what each method keeps (the reservoir, the penalty, the Fisher), `epoch`: one
  member's epoch of M for each method;
- `core`: the member-stacked group state and the compiled programs over the member axis,
  built once per run by `build_loop_programs`; `state`: initial states, keys, pools and the
  methods' memory sizes;
- `segments`: the host-side real and test segments;
- `phases`: the exposure phases that step real emulators (C's training, agent data);
- `shell`: restore, loop, logs, checkpoints, progress (`run_continual`); `records`: the
  epoch's log record and the checks on it;
- `results`: the per-replication curves read back from the run directory.
"""

from wmjax.continual.core import (
    EarlyStopping,
    GroupState,
    LoopPrograms,
    build_loop_programs,
    early_stopping_update,
)
from wmjax.continual.plan import MemberPlan, plan_epoch
from wmjax.continual.results import collect_results, read_log, read_rewards
from wmjax.continual.shell import run_continual
from wmjax.continual.state import controller_template, initial_state, param_template, pseudo_samples

__all__ = [
    "EarlyStopping",
    "GroupState",
    "LoopPrograms",
    "MemberPlan",
    "build_loop_programs",
    "collect_results",
    "controller_template",
    "early_stopping_update",
    "initial_state",
    "param_template",
    "plan_epoch",
    "pseudo_samples",
    "read_log",
    "read_rewards",
    "run_continual",
]
