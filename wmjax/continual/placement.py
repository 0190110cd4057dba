"""Where a group's members live: the member axis of a group's state, sharded over a mesh of
devices (`NamedSharding(Mesh(devices, ("member",)), P("member"))`), each device holding
`per_device` consecutive members.

A group's compiled programs run *shard-wise*: `Placement.map` dispatches the one
single-shard program once per device on that device's slice (JAX dispatches asynchronously,
so the devices compute at the same time) and assembles the outputs into member-sharded
arrays again. Each device thus runs exactly the program a group of `per_device` members runs
on one device, so a member's numbers do not depend on how many devices (or processes) the
run uses: bit-identical for the same `per_device`. Measured on this CPU, one `jax.jit` over
the sharded arguments (XLA's SPMD partitioner) gives the same speed-up but changes M's
training step in the last bits (3e-8 after one step), so the run does not use it for M's
programs; elementwise programs (`begin_epoch`, the finite check) do run as one SPMD call.

A group whose members do not fill its devices is padded with masked copies of its first
member (`Member.padding`): they compute and are never trained, logged or saved.

`member_layout` decides a run's layout once, when it starts, and records it in `layout.json`,
so a resumed run keeps it.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from wmjax.config import ConfigError, ExperimentConfig
from wmjax.continual.schedule import Member, member_groups
from wmjax.infra import distributed
from wmjax.infra.io import write_json_atomic
from wmjax.infra.progress import progress_write

MEMBER_AXIS = "member"


@dataclass(frozen=True, eq=False)
class Placement:
    """A group's devices: member i lives on `devices[i // per_device]`."""

    devices: tuple[Any, ...]
    per_device: int = 1

    @property
    def size(self) -> int:
        """Members of a group on this placement (padding included)."""
        return len(self.devices) * self.per_device

    # Built once per placement (cached in the instance's __dict__, which a frozen dataclass
    # allows): `place`, `assemble` and `map` read them for every leaf of every epoch.
    @functools.cached_property
    def mesh(self) -> Mesh:
        return Mesh(np.array(self.devices), (MEMBER_AXIS,))

    @functools.cached_property
    def sharding(self) -> NamedSharding:
        """The member axis partitioned over the devices."""
        return NamedSharding(self.mesh, PartitionSpec(MEMBER_AXIS))

    @functools.cached_property
    def replicated(self) -> NamedSharding:
        return NamedSharding(self.mesh, PartitionSpec())

    def place(self, tree: Any) -> Any:
        """Every leaf (leading axis: the group's members) sharded over the member axis."""
        return jax.device_put(tree, self.sharding)

    def replicate(self, tree: Any) -> Any:
        """Every leaf copied to every device (inputs all members read, like test segments)."""
        return jax.device_put(tree, self.replicated)

    def shards(self, tree: Any, *, stacked: bool = True) -> list[Any]:
        """Per device, what it computes on, committed to it: of a member-stacked `tree` its
        members' rows (a placed leaf's own shard; anything else, host arrays included, sliced
        and copied there), of a `stacked=False` tree (inputs every member reads, like the
        test segments) the whole, best from a `replicate`d copy already on the device."""
        k = self.per_device

        def local(leaf: Any, d: int) -> Any:
            device, wanted = self.devices[d], range(d * k, (d + 1) * k)
            if isinstance(leaf, jax.Array):
                for shard in leaf.addressable_shards:
                    if shard.device != device:
                        continue
                    data = shard.data
                    if stacked:
                        rows = range(*shard.index[0].indices(leaf.shape[0]))
                        if rows != wanted:  # e.g. a replicated leaf: take this device's rows
                            data = data[wanted.start - rows.start : wanted.stop - rows.start]
                    return jax.device_put(data, device)
            return jax.device_put(leaf[wanted.start : wanted.stop] if stacked else leaf, device)

        return [jax.tree.map(lambda x, d=d: local(x, d), tree) for d in range(len(self.devices))]

    def assemble(self, parts: Sequence[Any]) -> Any:
        """The member-sharded pytree of per-device pytrees (each on its device)."""

        def join(*xs: jax.Array) -> jax.Array:
            shape = (sum(x.shape[0] for x in xs), *xs[0].shape[1:])
            return jax.make_array_from_single_device_arrays(shape, self.sharding, list(xs))

        return jax.tree.map(join, *parts)

    def map(self, fn: Callable[..., Any], *trees: Any, shared: Any = None) -> Any:
        """`fn(d, *shard_d_of_trees, shared_on_d)` on every device d (dispatched without
        waiting, so the devices compute together), its outputs assembled into member-sharded
        arrays. `trees` are member-stacked; `shared` (not member-stacked: every member reads
        all of it) reaches each device whole. `fn` gets the device's index to pick a program
        per device (e.g. with or without simulated rollouts)."""
        per_tree = [self.shards(t) for t in trees]
        per_shared = self.shards(shared, stacked=False)
        outputs = [
            fn(d, *(p[d] for p in per_tree), per_shared[d]) for d in range(len(self.devices))
        ]
        return self.assemble(outputs)

    def shard_range(self, d: int) -> range:
        """The members (group indices) on device d."""
        return range(d * self.per_device, (d + 1) * self.per_device)


def placement_for(n_members: int, devices: Sequence[Any], *, stack: bool) -> Placement:
    """The placement of groups of a run over `devices`: one member per device, or with `stack`
    (`--vmap-replications`) ceil(n_members / devices) members per device (a condition's
    replications as one group)."""
    per_device = math.ceil(n_members / len(devices)) if stack else 1
    return Placement(tuple(devices), per_device)


LAYOUT_FILE = "layout.json"
"""How the run's members were laid out when it started (groups, devices, processes)."""


def member_layout(
    out: Path, config: ExperimentConfig, devices: Sequence[Any], processes: distributed.Processes
) -> tuple[Placement, list[list[Member]]]:
    """The placement of every group and the groups of `config`'s members: the layout recorded
    in `out/layout.json` when the run started (a resumed run keeps it, so its numbers do not
    change), else the layout of `devices` (`config.devices` of them, 0 for all), recorded by
    process 0 (a run with checkpoints but no such file: one device). A ConfigError (one line)
    when the recorded layout needs more devices than this process has, or another number of
    processes."""
    path = out / LAYOUT_FILE
    recorded = _recorded_layout(path)
    if recorded is not None:
        n_devices, per_device, n_processes = (
            recorded["devices"],
            recorded["per_device"],
            recorded["processes"],
        )
    elif _one_member_groups(out, config):  # a run from before layout.json: one device
        n_devices, n_processes = 1, 1
        per_device = config.replications if config.vmap_replications else 1
    else:
        if config.devices > len(devices):
            raise ConfigError(
                f"devices={config.devices} is invalid: allowed 0 (every device) or 1.."
                f"{len(devices)} (this process's devices)"
            )
        wanted = list(devices[: config.devices or len(devices)])
        n_replications = len(config.replication_ids)
        n_members = n_replications * (2 if config.grouping == "replication" else 1)
        if not config.vmap_replications:
            wanted = wanted[: max(1, min(len(wanted), n_members))]
        placement = placement_for(n_replications, wanted, stack=config.vmap_replications)
        n_devices, per_device, n_processes = len(wanted), placement.per_device, processes.count
    if n_devices > len(devices) or n_processes != processes.count:
        raise ConfigError(
            f"out={str(out)!r} holds a run laid out over {n_devices} device(s) per process and "
            f"{n_processes} process(es) ({LAYOUT_FILE}); this process has {len(devices)} and the "
            f"run {processes.count}: resume with at least {n_devices} device(s) and "
            f"{n_processes} process(es), or choose another --out"
        )
    placement = Placement(tuple(devices[:n_devices]), per_device)
    groups, grown = _groups_of(recorded, config, placement.size)
    if (recorded is None or grown) and processes.is_main:
        write_json_atomic(
            path,
            {
                "devices": n_devices,
                "per_device": per_device,
                "processes": n_processes,
                "groups": [[m.name for m in g] for g in groups],
            },
        )
    return placement, groups


def _groups_of(
    recorded: dict | None, config: ExperimentConfig, group_size: int
) -> tuple[list[list[Member]], bool]:
    """The run's groups and whether they grew: the groups `recorded` names (a run that started
    with fewer replications keeps them, so its finished members are not trained again), then
    groups of the replications of `config.replication_ids` that no recorded group holds, laid
    out as a fresh run lays them out (`member_groups`). Without a record: a fresh layout."""
    try:
        old = [[Member.from_name(n) for n in g] for g in (recorded or {}).get("groups", [])]
    except (TypeError, ValueError, AttributeError):
        old = []  # a layout.json from before groups were recorded, or damaged: lay out afresh
    held = {m.replication for g in old for m in g if not m.padding}
    if not old or not held <= set(config.replication_ids):
        # no record, or one of replications this config does not hold (a run directory reused
        # with its config.json removed): the config's own layout, as before groups grew
        return member_groups(config, group_size, grouping=config.grouping), False
    missing = [r for r in config.replication_ids if r not in held]
    if not missing:
        return old, False
    new = member_groups(config, group_size, grouping=config.grouping, replications=missing)
    return old + new, True


def _recorded_layout(path: Path) -> dict | None:
    """The layout `path` records; None where it is missing, or damaged (one warning: it is laid
    out again, as when the run started, over the same devices)."""
    if not path.exists():
        return None
    try:
        recorded = json.loads(path.read_text())
        if all(isinstance(recorded.get(k), int) for k in ("devices", "per_device", "processes")):
            return recorded
    except (ValueError, UnicodeDecodeError, AttributeError):
        pass
    progress_write(
        f"warning: {path} is damaged: the members are laid out again over this process's devices"
    )
    return None


def _one_member_groups(out: Path, config: ExperimentConfig) -> bool:
    """The run's checkpoints hold one member per group (a run of one device)."""
    folder = out / "checkpoints"
    groups = [p for p in folder.glob("group*") if p.name[5:].isdigit()] if folder.is_dir() else []
    n_members = config.replications * 2
    if not folder.is_dir() or config.vmap_replications:
        return False
    return not groups or len(groups) >= n_members
