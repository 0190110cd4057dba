"""Several processes in one run (`wmjax.infra.distributed`): two real processes on localhost, two
CPU devices each (as two machines of two cores), train their own groups of members and
checkpoint them; process 0 writes the metrics, which equal the single-process run's."""

from __future__ import annotations

import json
import os
import socket

import pytest
from cli_helpers import before_the_loop, run_cli

from wmjax.config import ConfigError
from wmjax.infra import distributed


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        return probe.getsockname()[1]


def test_two_processes_on_localhost_equal_one_process(smoke_run, tmp_path):
    reference = json.loads((smoke_run / "run" / "metrics.json").read_text())
    out = before_the_loop(smoke_run, tmp_path / "run")
    port = free_port()
    processes = [
        run_cli(
            out,
            smoke_run / "data",
            "--distributed.coordinator",
            f"localhost:{port}",
            "--distributed.num-processes",
            "2",
            "--distributed.process-id",
            str(k),
            popen=True,
            capture=True,
            figures=False,  # the metrics are what this test compares
        )
        for k in (0, 1)
    ]
    outputs = ["".join(p.communicate(timeout=600)) for p in processes]
    for k, (process, output) in enumerate(zip(processes, outputs, strict=True)):
        assert process.returncode == 0, f"process {k}:\n{output[-3000:]}"
    assert "2 processes" in outputs[0].splitlines()[0]
    assert "process 1: its members are done" in outputs[1]
    layout = json.loads((out / "layout.json").read_text())
    # each process's two devices train one group (the reference's, so its programs are
    # the reference run's, from the session's compilation cache on process 0)
    assert (layout["processes"], layout["devices"], len(layout["groups"])) == (2, 2, 2)
    # group 1 is process 1's: its checkpoints are its own (not orbax's collective)
    assert list((out / "checkpoints" / "group1").glob("*/state.npz"))
    assert list((out / "checkpoints" / "group0").glob("*/state.npz"))
    assert (out / "tensorboard" / "process1").is_dir()
    resumed = json.loads((out / "metrics.json").read_text())
    assert resumed["replications"] == reference["replications"]
    assert resumed["summary"] == reference["summary"]
    assert (out / "report.md").exists()


def test_settings_come_from_flags_else_the_environment(monkeypatch):
    for name in distributed.ENV_VARS:
        monkeypatch.delenv(name, raising=False)
    assert distributed.settings("", 1, 0) == ("", 1, 0)
    assert distributed.settings("h:1", 2, 1) == ("h:1", 2, 1)
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "h:2")
    with pytest.raises(ConfigError, match="JAX_NUM_PROCESSES is unset"):
        distributed.settings("", 1, 0)
    monkeypatch.setenv("JAX_NUM_PROCESSES", "3")
    monkeypatch.setenv("JAX_PROCESS_ID", "2")
    assert distributed.settings("", 1, 0) == ("h:2", 3, 2)
    with pytest.raises(ConfigError, match="distributed.coordinator='' is invalid"):
        distributed.initialize("", 2, 0)
    with pytest.raises(ConfigError, match=r"process_id=2 is invalid: allowed 0\.\.1"):
        distributed.initialize("h:1", 2, 2)
    assert distributed.Processes(1, 2).owns(3) and not distributed.Processes(1, 2).owns(2)


def test_the_entry_point_exposes_one_host_device_per_core_unless_xla_flags_is_set():
    from wmjax.infra.runtime import HOST_DEVICES_FLAG, expose_host_devices

    environ: dict = {}
    cores = expose_host_devices(environ)
    assert cores == len(os.sched_getaffinity(0))
    assert environ["XLA_FLAGS"] == f"{HOST_DEVICES_FLAG}={cores}"
    mine = {"XLA_FLAGS": "--xla_cpu_use_thunk_runtime=false"}
    assert expose_host_devices(mine) is None
    assert mine == {"XLA_FLAGS": "--xla_cpu_use_thunk_runtime=false"}
