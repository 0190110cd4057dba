"""Run the benchmark sections and print `BENCH <section>.<metric> <value> <unit>` lines.

    python -m bench                 # every section
    python -m bench --section vae   # one section (make bench SECTION=vae)

Each section is a module `bench/bench_<section>.py` with `run(report)`; it calls
`report(metric, value, unit)` per measurement (ratios use the unit "x"). Every line is also
written to `bench.json` in the working directory. Like `python -m wmjax.run`, the benchmarks
see one XLA host device per core unless XLA_FLAGS is set (`XLA_FLAGS=
--xla_force_host_platform_device_count=1 make bench` measures the single-device setting).
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
import time
from pathlib import Path

from wmjax.infra.runtime import expose_host_devices

expose_host_devices()  # before any section starts JAX, as the run's entry point does

import bench  # noqa: E402
from wmjax.infra.hardware import cpu_info, resolve_compute_dtype  # noqa: E402


def available_sections() -> list[str]:
    return sorted(
        m.name.removeprefix("bench_")
        for m in pkgutil.iter_modules(bench.__path__)
        if m.name.startswith("bench_")
    )


def machine_line() -> tuple[dict, str]:
    """What every measurement of this run was taken on: bench.json's `machine` and the first
    line printed (the CPU, its extensions, and the dtype of the sections)."""
    cpu = cpu_info()
    auto, why = resolve_compute_dtype("auto", "cpu", cpu)
    machine = {"cpu": cpu.to_dict(), "cpu_preset_compute_dtype": auto}
    line = (
        f"bench on {cpu.describe()}; the sections at the cpu preset's sizes (continual) compute "
        f"in {auto} ({why}), the others in float32 unless a metric names bf16"
    )
    return machine, line


def main(argv: list[str] | None = None) -> int:
    sections = available_sections()
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    parser.add_argument("--section", default="", help=f"one of {sections}; empty runs all")
    parser.add_argument("--out", default="bench.json", help="where to write all measurements")
    args = parser.parse_args(argv)
    chosen = [args.section] if args.section else sections
    for name in chosen:
        if name not in sections:
            print(f"error: --section {name!r} is not one of {sections}", file=sys.stderr)
            return 2

    machine, line = machine_line()
    print(line, flush=True)
    results: dict[str, dict] = {}
    out_path = Path(args.out)
    if out_path.exists():  # keep other sections' earlier numbers when running one section
        try:
            results = json.loads(out_path.read_text())
        except json.JSONDecodeError:
            results = {}

    for name in chosen:
        module = importlib.import_module(f"bench.bench_{name}")

        def report(metric: str, value: float, unit: str, _section: str = name) -> None:
            key = f"{_section}.{metric}"
            print(f"BENCH {key} {value:.4g} {unit}", flush=True)
            results[key] = {"value": float(value), "unit": unit, "time": time.time()}

        module.run(report)
        results["machine"] = machine  # the CPU of the last section run
        tmp = out_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(results, indent=2, sort_keys=True))
        tmp.replace(out_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
