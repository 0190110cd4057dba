"""What a run computes on: `resolve_precision` makes the config's `auto` dtype concrete (the
dtype the run directory started with, else what this device computes natively) and
`machine_record` is what timings.json says the times were measured on."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from wmjax.config import ExperimentConfig
from wmjax.infra.hardware import cpu_info, resolve_compute_dtype
from wmjax.infra.progress import Log


def resolve_precision(config: ExperimentConfig, log: Log = print) -> ExperimentConfig:
    """`config` with `precision.compute_dtype` concrete: "auto" becomes the dtype a run in
    `config.run_dir` started with (its config.json), or else what this device computes
    natively (`wmjax.infra.hardware`); one log line names the dtype, why, and the CPU."""
    import jax

    requested, cpu = config.precision.compute_dtype, cpu_info()
    recorded = _recorded(config).get("precision", {}).get("compute_dtype")
    if requested == "auto" and recorded in ("float32", "bfloat16"):
        dtype, why = recorded, "auto: the dtype this run directory started with"
    else:
        dtype, why = resolve_compute_dtype(requested, jax.default_backend(), cpu)
    log(f"[run] computing in {dtype} ({why}); CPU: {cpu.describe()}")
    return dataclasses.replace(
        config, precision=dataclasses.replace(config.precision, compute_dtype=dtype)
    )


def _recorded(config: ExperimentConfig) -> dict:
    path = Path(config.run_dir).absolute() / "config.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}  # no run there yet (a damaged one is reported by prepare_run_dir)


def machine_record(config: ExperimentConfig) -> dict:
    """What the timings were measured on: the CPU, JAX's backend and devices, the dtype."""
    import jax

    return {
        "cpu": cpu_info().to_dict(),
        "backend": jax.default_backend(),
        "devices": sorted({d.device_kind for d in jax.local_devices()}),
        "compute_dtype": config.precision.compute_dtype,
    }
