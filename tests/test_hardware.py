"""The rules of `precision.compute_dtype = "auto"` and `vae.patch_products = "auto"` on
recorded CPU flag sets and families (one machine cannot show every kind), the CPU description
every timing carries, and a run's first lines."""

from __future__ import annotations

import dataclasses

import pytest

from wmjax.infra.hardware import (
    CpuInfo,
    parse_cpuinfo,
    resolve_compute_dtype,
    resolve_patch_products,
)

# /proc/cpuinfo excerpts of the two CPUs the project's timings were measured on
INTEL_SAPPHIRE_RAPIDS = """processor\t: 0
model name\t: Intel(R) Xeon(R) Processor
flags\t\t: fpu sse2 avx avx2 fma avx512f avx512bw avx512_bf16 avx512_fp16 amx_bf16 amx_tile amx_int8
processor\t: 1
model name\t: Intel(R) Xeon(R) Processor
"""
AMD_ZEN3 = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 25
model name\t: AMD EPYC 7B13
flags\t\t: fpu sse2 avx avx2 fma bmi2 sha_ni vaes
"""
AMD_ZEN1 = AMD_ZEN3.replace("cpu family\t: 25", "cpu family\t: 23").replace("7B13", "7601")
AVX512_BF16_ONLY = (
    "model name\t: Intel(R) Xeon(R) Cooper Lake\nflags\t\t: avx2 avx512f avx512_bf16\n"
)


def test_cpuinfo_is_parsed_into_model_cores_and_extensions() -> None:
    intel = parse_cpuinfo(INTEL_SAPPHIRE_RAPIDS, cores=2)
    assert intel.model == "Intel(R) Xeon(R) Processor" and intel.cores == 2
    assert intel.extensions == ["AVX2", "AVX-512", "AVX512-BF16", "AMX", "AMX-BF16"]
    amd = parse_cpuinfo(AMD_ZEN3, cores=2)
    assert amd.extensions == ["AVX2"]
    assert amd.describe() == "AMD EPYC 7B13, 2 cores, AVX2"
    assert (amd.vendor, amd.family) == ("AuthenticAMD", 25)
    assert (intel.vendor, intel.family) == ("", None)  # the excerpt names neither
    assert parse_cpuinfo("", cores=1).flags == frozenset()


@pytest.mark.parametrize(
    ("text", "backend", "dtype"),
    [
        (INTEL_SAPPHIRE_RAPIDS, "cpu", "bfloat16"),  # AMX-BF16
        (AVX512_BF16_ONLY, "cpu", "bfloat16"),
        (AMD_ZEN3, "cpu", "float32"),  # AVX2 only: bfloat16 is emulated
        ("", "cpu", "float32"),  # flags unknown
        (AMD_ZEN3, "gpu", "bfloat16"),  # the device decides, not the host CPU
    ],
)
def test_auto_is_bfloat16_only_where_it_is_native(text: str, backend: str, dtype: str) -> None:
    resolved, why = resolve_compute_dtype("auto", backend, parse_cpuinfo(text, cores=2))
    assert resolved == dtype and why.startswith("auto")


@pytest.mark.parametrize("explicit", ["float32", "bfloat16"])
def test_an_explicit_dtype_wins(explicit: str) -> None:
    amd, intel = parse_cpuinfo(AMD_ZEN3, 2), parse_cpuinfo(INTEL_SAPPHIRE_RAPIDS, 2)
    for cpu in (amd, intel):
        assert resolve_compute_dtype(explicit, "cpu", cpu) == (explicit, "set explicitly")


def test_a_run_resolves_auto_once_and_resumes_with_it(tmp_path) -> None:
    """`resolve_precision` logs the dtype, why and the CPU; a run directory's recorded dtype
    wins over the machine's on resume."""
    import dataclasses
    import json

    from wmjax.config import PrecisionConfig
    from wmjax.config.presets import preset
    from wmjax.pipeline.machine import resolve_for_machine

    config = dataclasses.replace(
        preset("cpu"), out=str(tmp_path / "run"), precision=PrecisionConfig("auto")
    )
    lines: list[str] = []
    resolved = resolve_for_machine(config, lines.append)
    assert resolved.precision.compute_dtype in ("float32", "bfloat16")
    assert lines[0].startswith(f"[run] computing in {resolved.precision.compute_dtype} (auto")
    assert "CPU: " in lines[0] and "cores" in lines[0]
    (tmp_path / "run").mkdir()
    other = "float32" if resolved.precision.compute_dtype == "bfloat16" else "bfloat16"
    (tmp_path / "run" / "config.json").write_text(
        json.dumps({"precision": {"compute_dtype": other}})
    )
    assert resolve_for_machine(config, lines.append).precision.compute_dtype == other
    assert isinstance(CpuInfo("x", 1, frozenset()).to_dict()["extensions"], list)


@pytest.mark.parametrize(
    ("text", "backend", "products"),
    [
        (AMD_ZEN3, "cpu", False),  # XLA's convolutions: the products at 0.83× of them there
        (AMD_ZEN1, "cpu", True),  # the products: 1.38× of the convolutions there
        (INTEL_SAPPHIRE_RAPIDS, "cpu", True),
        ("", "cpu", True),  # the CPU unknown
        (AMD_ZEN3, "gpu", True),  # the device decides, not the host CPU
    ],
)
def test_auto_picks_the_form_of_v_measured_faster_on_the_cpu(text, backend, products) -> None:
    resolved, why = resolve_patch_products("auto", backend, parse_cpuinfo(text, cores=2))
    assert resolved is products and why.startswith("auto")
    for explicit in (True, False):
        cpu = parse_cpuinfo(text, cores=2)
        assert resolve_patch_products(explicit, backend, cpu) == (explicit, "set explicitly")


def test_a_run_keeps_the_form_of_v_it_started_with(tmp_path) -> None:
    """`vae.patch_products = "auto"` resolves on this machine and logs the form; a run
    directory's recorded form wins on resume, and one recorded before the field existed
    trained with XLA's convolutions."""
    import json

    from wmjax.config.presets import preset
    from wmjax.infra.hardware import concrete_patch_products
    from wmjax.pipeline.machine import resolve_for_machine

    config = dataclasses.replace(preset("cpu"), out=str(tmp_path / "run"))
    assert config.vae.patch_products == "auto" and preset("smoke").vae.patch_products is True
    lines: list[str] = []
    mine = resolve_for_machine(config, lines.append).vae.patch_products
    assert mine is concrete_patch_products("auto")
    assert lines[1].startswith("[run] V trains its stride-1 convolutions as ")
    assert "(auto: " in lines[1]
    (tmp_path / "run").mkdir()
    recorded = {"precision": {"compute_dtype": "float32"}, "vae": {"patch_products": not mine}}
    (tmp_path / "run" / "config.json").write_text(json.dumps(recorded))
    lines.clear()
    assert resolve_for_machine(config, lines.append).vae.patch_products is (not mine)
    assert "the form this run directory started with" in lines[1]
    (tmp_path / "run" / "config.json").write_text(json.dumps({"vae": {}}))
    assert resolve_for_machine(config, lines.append).vae.patch_products is False
    explicit = dataclasses.replace(config, vae=dataclasses.replace(config.vae, patch_products=True))
    assert resolve_for_machine(explicit, lines.append).vae.patch_products is True
