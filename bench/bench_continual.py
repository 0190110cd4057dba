"""Section `continual`: wall time of one M epoch as the loop runs it, one compiled
train-and-score call (cpu/paper sizes: 100 batches of 16 real segments of 32 steps, plus 16
simulated with rehearsal; H = 256, G = 5; then the test loss of the three tasks) with and without
rehearsal, and of R = 3 replications (both conditions each) run member by member in sequence
vs one vmapped group per condition. Then members in parallel on the XLA host devices
(`wmjax.continual.placement`, one member per device): two members' epoch on 2 devices vs the
same two one after another (R2), and the 20 members of 10 replications in groups by condition
vs in sequence (R10), and grouped by replication instead (both conditions side by side); and
the ceiling of the R2 ratio on this machine: one member's epoch pinned to one core against the
same with both cores (`members_parallel_ceiling_R2`, `_one_member_ceiling`). The share of
the cores' float32 FMA peak one member's epoch reaches (`fraction_of_peak_with`, `_without`)
and a group-epoch as the run trains it, one member per device (`fraction_of_peak_group_*`).
Synthetic latents: the cost does not depend on what the latents hold."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import time_call
from wmjax.config.presets import preset
from wmjax.continual import build_loop_programs, initial_state, pseudo_samples
from wmjax.continual.core import member_slice, slim, stack_members
from wmjax.continual.epoch import Memory
from wmjax.continual.placement import Placement
from wmjax.continual.plan import plan_member
from wmjax.continual.schedule import Exposure, Member, Position
from wmjax.continual.segments import fixed_test_segments, real_epoch_batches
from wmjax.continual.state import memory_weights
from wmjax.data.latents import Latents
from wmjax.methods import METHODS
from wmjax.methods.variant import epoch_variant

REPLICATIONS = 3


def _latents(rng: np.random.Generator, n_rollouts: int = 20, length: int = 200) -> Latents:
    frames = n_rollouts * length
    return Latents(
        mu=rng.standard_normal((frames, 32)).astype(np.float16),
        logvar=np.full((frames, 32), -2.0, np.float16),
        actions=rng.integers(0, 6, frames).astype(np.int32),
        rewards=np.zeros(frames, np.float32),
        dones=np.zeros(frames, np.float32),
        offsets=np.arange(0, frames + 1, length).astype(np.int64),
    )


def _setup():
    """(programs, epoch_of): the loop's programs at cpu sizes with every method, and
    `epoch_of(n, with_sim, method=None)`, a blocking call of one epoch of n members of a
    method after the first exposure (default: with or without rehearsal; its arguments in
    `.args`, its program in `.fn`)."""
    cpu = preset("cpu")
    # M's epochs only: C (on by default in `cpu`) is timed in the controller section
    config = dataclasses.replace(
        cpu,
        replications=REPLICATIONS,
        methods=METHODS,
        a2c=dataclasses.replace(cpu.a2c, enabled=False),
    )
    rng = np.random.default_rng(0)
    latents = {t: _latents(rng) for t in config.tasks}
    programs = build_loop_programs(config)
    state = initial_state(programs, [Member(0, "with_rehearsal")])
    pool = slim(pseudo_samples(programs, member_slice(state.snapshot, 0), 0, 1))
    pos = Position(1, 0, config.tasks[0])
    mdn = config.mdn
    real = real_epoch_batches(
        latents[pos.task],
        seed=0,
        replication=0,
        position=pos,
        n_steps=mdn.batches_per_epoch,
        batch_size=config.rehearsal.real_per_batch,
        seq_len=mdn.seq_len,
    )
    test_segments = stack_members(
        [
            fixed_test_segments(latents[t], mdn.eval_segments, mdn.seq_len, mdn.eval_seed + j)
            for j, t in enumerate(config.tasks)
        ]
    )

    def epoch_of(n_members: int, with_sim: bool = True, *, method: str | None = None):
        method = method or ("with_rehearsal" if with_sim else "without_rehearsal")
        members = [Member(r, method) for r in range(n_members)]
        plans = [
            plan_member([Exposure(pos.task, 2)] * 2, m, 2, first_epoch=0, on_demand=False)
            for m in members
        ]
        start = initial_state(programs, members)
        variant = epoch_variant(
            [m.spec for m in members], np.ones(n_members, bool), programs.config.baselines
        )
        args = (
            start.train,
            Memory(start.snapshot, start.reservoir, start.penalty_state),
            stack_members([real] * n_members),
            stack_members([pool] * n_members) if variant.reads_pool else None,
            memory_weights(config, members, plans),
            jnp.stack([jax.random.PRNGKey(i) for i in range(n_members)]),
            jnp.stack([jax.random.PRNGKey(100 + i) for i in range(n_members)])
            if variant.fills_reservoir
            else None,
            jnp.ones((n_members,), bool),
            test_segments,
        )
        fn = programs.train_and_score[variant]
        call = lambda: jax.block_until_ready(fn(*args))  # noqa: E731
        call.args, call.fn = args, fn
        return call

    return programs, epoch_of


def one_member_epoch_s() -> float:
    """Median seconds of one member's epoch with rehearsal (run in a child process, pinned or
    not, by `_one_member_ceiling`)."""
    _, epoch_of = _setup()
    return time_call(epoch_of(1, True), repeats=3)[1]


def _one_member_ceiling(report) -> None:
    """How far two members on two cores can beat them one after another: each member alone on
    one core (a child pinned with taskset) against alone with both cores (a child unpinned).
    Two members at once can at best take the pinned time, one after another take twice the
    unpinned time, so 2 * unpinned / pinned bounds `members_parallel_vs_sequential_R2`."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    if shutil.which("taskset") is None or (os.cpu_count() or 1) < 2:
        print("(continual: no taskset or one core; skipping the one-core ceiling)")
        return
    code = "from bench.bench_continual import one_member_epoch_s; print(one_member_epoch_s())"
    root = Path(__file__).resolve().parents[1]

    def child(prefix: list[str]) -> float:
        out = subprocess.run(
            [*prefix, sys.executable, "-c", code],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        )
        return float(out.stdout.strip().splitlines()[-1])

    pinned = child(["taskset", "-c", "0"])
    unpinned = child([])
    report("epoch_s_one_member_1core", pinned, "s")
    report("epoch_s_one_member_2cores", unpinned, "s")
    report("members_parallel_ceiling_R2", 2 * unpinned / pinned, "x")


def run(report) -> None:
    programs, epoch_of = _setup()
    compile_s, with_one = time_call(epoch_of(1, True), repeats=3)
    _, without_one = time_call(epoch_of(1, False), repeats=3)
    _, with_group = time_call(epoch_of(REPLICATIONS, True), repeats=3)
    _, without_group = time_call(epoch_of(REPLICATIONS, False), repeats=3)
    sequential = REPLICATIONS * (with_one + without_one)
    vmapped = with_group + without_group
    report("compile_s", compile_s, "s")
    report("epoch_s_with_rehearsal", with_one, "s")
    report("epoch_s_without_rehearsal", without_one, "s")
    report("epoch_s_sequential_R3", sequential, "s")
    report("epoch_s_vmapped_R3", vmapped, "s")
    report("vmapped_vs_sequential_R3", sequential / vmapped, "x")
    _fraction_of_peak(report, programs.config, {"with": with_one, "without": without_one})
    _methods(report, epoch_of, with_one, {"without_rehearsal": without_one})
    _members_in_parallel(report, programs, epoch_of)
    _one_member_ceiling(report)


def _methods(report, epoch_of, with_s: float, measured: dict[str, float]) -> None:
    """Each baseline's epoch (one member, after the first exposure: its memory in use)
    against the paper's pseudo-rehearsal in the same run (`epoch_<method>_vs_with_rehearsal`;
    below 1: cheaper); `measured` holds the seconds of methods timed already."""
    for method in METHODS:
        if method == "with_rehearsal":
            continue
        seconds = measured.get(method)
        if seconds is None:
            _, seconds = time_call(epoch_of(1, method=method), repeats=3)
            report(f"epoch_s_{method}", seconds, "s")
        report(f"epoch_{method}_vs_with_rehearsal", seconds / with_s, "x")


def _fraction_of_peak(report, config, seconds: dict[str, float], *, members: int = 1) -> None:
    """The share of the cores' float32 FMA peak that `members` members' epochs taking
    `seconds` (keys "with", "without": with and without rehearsal) reach (`bench/flops.py`
    counts the matmul FLOPs from the shapes); one member: `fraction_of_peak_<key>`, a group:
    `fraction_of_peak_group_<key>`."""
    from bench.flops import clock_ghz, epoch_flops, fma_peak_flops
    from wmjax.infra.hardware import cpu_info

    peak = fma_peak_flops(cpu_info(), clock_ghz())
    prefix = "fraction_of_peak_" if members == 1 else "fraction_of_peak_group_"
    if members == 1:
        report("peak_gflops_fp32_fma", peak / 1e9, "GFLOP/s")
    for name, s in seconds.items():
        flops = members * epoch_flops(config, with_rehearsal=name == "with")
        if members == 1:
            report(f"epoch_gflop_{name}", flops / 1e9, "GFLOP")
        report(f"{prefix}{name}", flops / s / peak, "x")


def _members_in_parallel(report, programs, epoch_of) -> None:
    """Members on separate devices, shard-wise, as the shell runs a group (two host devices
    here); `epoch_of(n, with_sim)` gives one member's arguments to copy per member."""
    devices = jax.local_devices()
    if len(devices) < 2:
        print("(continual: one device; the members-in-parallel lines need two)")
        return
    placement = Placement(tuple(devices[:2]))
    one_member = {w: epoch_of(1, w) for w in (True, False)}
    args = {w: one_member[w].args for w in (True, False)}
    fns = {w: one_member[w].fn for w in (True, False)}

    def sequential(conditions):  # members one after another, one device
        return lambda: jax.block_until_ready([fns[w](*args[w]) for w in conditions])

    def parallel(groups):  # each group: its 2 members on the 2 devices at once
        def step():
            outs = []
            for conditions in groups:
                per_device = [
                    jax.device_put(args[w], placement.devices[d]) for d, w in enumerate(conditions)
                ]
                outs.append([fns[w](*a) for w, a in zip(conditions, per_device, strict=True)])
            return jax.block_until_ready(outs)

        return step

    time_call(parallel([(True, True), (False, False)]), repeats=1)  # compile on device 1
    _, seq_r2 = time_call(sequential([True, True]), repeats=3)
    _, par_r2 = time_call(parallel([(True, True)]), repeats=3)
    _, par_r2_without = time_call(parallel([(False, False)]), repeats=3)
    report("epoch_s_members_sequential_R2", seq_r2, "s")
    report("epoch_s_members_parallel_R2", par_r2, "s")
    report("epoch_s_members_parallel_R2_without", par_r2_without, "s")
    report("members_parallel_vs_sequential_R2", seq_r2 / par_r2, "x")
    # a group-epoch as the run trains it (`grouping` condition: one member per device)
    seconds = {"with": par_r2, "without": par_r2_without}
    _fraction_of_peak(report, programs.config, seconds, members=len(placement.devices))
    n = 10  # the paper's replications: 20 members
    _, seq_r10 = time_call(sequential([True, False] * n), repeats=1)
    by_condition = [(True, True)] * (n // 2) + [(False, False)] * (n // 2)
    _, par_r10 = time_call(parallel(by_condition), repeats=1)
    _, by_replication = time_call(parallel([(True, False)] * n), repeats=1)
    report("epoch_s_members_sequential_R10", seq_r10, "s")
    report("epoch_s_members_parallel_R10", par_r10, "s")
    report("epoch_s_members_parallel_by_replication_R10", by_replication, "s")
    report("members_parallel_vs_sequential_R10", seq_r10 / par_r10, "x")
    report("grouping_condition_vs_replication_R10", by_replication / par_r10, "x")
