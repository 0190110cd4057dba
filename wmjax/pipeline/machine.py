"""What a run computes on: `resolve_for_machine` makes the config's `auto` choices concrete (the
dtype and V's form the run directory started with, else what this machine computes natively
or fastest) and `machine_record` is what timings.json says the times were measured on."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from wmjax.config import ExperimentConfig
from wmjax.config.experiment import upgrade_recorded
from wmjax.infra.hardware import cpu_info, resolve_compute_dtype, resolve_patch_products
from wmjax.infra.progress import Log


def resolve_for_machine(config: ExperimentConfig, log: Log = print) -> ExperimentConfig:
    """`config` with `precision.compute_dtype` and `vae.patch_products` concrete: "auto"
    becomes what a run in `config.run_dir` started with (its config.json), or else what this
    device computes natively (the dtype) or measured fastest (V's form; both by
    `wmjax.infra.hardware`); a log line each names the choice, why, and (the dtype's) the
    CPU."""
    import jax

    backend, cpu, recorded = jax.default_backend(), cpu_info(), _recorded(config)
    started = recorded.get("precision", {}).get("compute_dtype")
    dtype, why = _kept_or_resolved(
        config.precision.compute_dtype,
        started if started in ("float32", "bfloat16") else None,
        "dtype",
        lambda requested: resolve_compute_dtype(requested, backend, cpu),
    )
    log(f"[run] computing in {dtype} ({why}); CPU: {cpu.describe()}")
    started = recorded.get("vae", {}).get("patch_products")
    products, why = _kept_or_resolved(
        config.vae.patch_products,
        started if isinstance(started, bool) else None,
        "form",
        lambda requested: resolve_patch_products(requested, backend, cpu),
    )
    form = "patch products" if products else "XLA's convolutions"
    log(f"[run] V trains its stride-1 convolutions as {form} ({why})")
    return dataclasses.replace(
        config,
        precision=dataclasses.replace(config.precision, compute_dtype=dtype),
        vae=dataclasses.replace(config.vae, patch_products=products),
    )


def _kept_or_resolved(requested, started, what: str, resolve) -> tuple:
    """(value, why): for "auto", the value a run directory `started` with (None: none
    recorded), else `resolve(requested)`."""
    if requested == "auto" and started is not None:
        return started, f"auto: the {what} this run directory started with"
    return resolve(requested)


def _recorded(config: ExperimentConfig) -> dict:
    path = Path(config.run_dir).absolute() / "config.json"
    try:
        return upgrade_recorded(json.loads(path.read_text()))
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
