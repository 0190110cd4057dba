"""Several processes (and hosts) in one run, with JAX's own distributed runtime.

`initialize` starts `jax.distributed` from `--distributed.coordinator/num-processes/process-id`,
or else from the environment (`JAX_COORDINATOR_ADDRESS`, `JAX_NUM_PROCESSES`,
`JAX_PROCESS_ID`); a run without either is one process. Members are independent between
exposure boundaries, so processes share no arrays: each trains and checkpoints its own groups
of members on its own devices (`wmjax.continual.shell`), and they meet only at barriers of
JAX's coordination service (`barrier`): after process 0 has prepared the run directory, the
data, V and the latents, and after every group has finished, before process 0 writes the
metrics, figures and report.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from wmjax.config import ConfigError

ENV_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")
BARRIER_TIMEOUT_S = 24 * 3600
"""How long a process waits at a barrier for the others (process 0 may train V meanwhile)."""


@dataclass(frozen=True)
class Processes:
    """This process's place in the run."""

    index: int = 0
    count: int = 1

    @property
    def is_main(self) -> bool:
        """The process that prepares the run and writes its metrics, figures and report."""
        return self.index == 0

    def owns(self, group: int) -> bool:
        """Whether this process trains group `group` (groups go round-robin over processes)."""
        return group % self.count == self.index


_STARTED: Processes | None = None


def settings(coordinator: str, num_processes: int, process_id: int) -> tuple[str, int, int]:
    """The (coordinator, processes, process id) of the flags, else of the environment; a
    ConfigError naming the variable when the environment's are incomplete or not integers."""
    if coordinator or num_processes > 1:
        return coordinator, num_processes, process_id
    values = {name: os.environ.get(name, "") for name in ENV_VARS}
    if not any(values.values()):
        return "", 1, 0
    missing = [name for name, value in values.items() if not value]
    if missing:
        raise ConfigError(
            f"{missing[0]} is unset: allowed all of {', '.join(ENV_VARS)} set, or none"
        )
    try:
        count, index = int(values["JAX_NUM_PROCESSES"]), int(values["JAX_PROCESS_ID"])
    except ValueError:
        raise ConfigError(
            "JAX_NUM_PROCESSES and JAX_PROCESS_ID are invalid: allowed integers"
        ) from None
    return values["JAX_COORDINATOR_ADDRESS"], count, index


def initialize(coordinator: str = "", num_processes: int = 1, process_id: int = 0) -> Processes:
    """Join the run's processes (a no-op for one process; once per interpreter)."""
    global _STARTED
    coordinator, count, index = settings(coordinator, num_processes, process_id)
    if count < 1 or not 0 <= index < count:
        raise ConfigError(
            f"distributed.process_id={index} is invalid: allowed 0..{count - 1} "
            f"(distributed.num_processes={count})"
        )
    if count > 1 and not coordinator:
        raise ConfigError(
            "distributed.coordinator='' is invalid: allowed host:port of process 0 when "
            f"distributed.num_processes={count}"
        )
    if _STARTED is not None:
        return _STARTED
    if count > 1:
        import jax

        jax.distributed.initialize(coordinator, count, index)
    _STARTED = Processes(index, count)
    return _STARTED


def current() -> Processes:
    """This process's place (one process unless `initialize` joined several)."""
    return _STARTED or Processes()


def barrier(name: str) -> None:
    """Wait until every process of the run reaches barrier `name` (unique per barrier)."""
    if current().count == 1:
        return
    from orbax.checkpoint import multihost

    # naming the processes makes orbax wait at the coordination service's barrier (with our
    # timeout), not in a collective of the devices (gloo's, which gives up after 30 s)
    multihost.sync_global_processes(
        f"wmjax:{name}", timeout=BARRIER_TIMEOUT_S, processes=set(range(current().count))
    )
