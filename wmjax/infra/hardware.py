"""What the machine computes with: the CPU's model, cores and the vector extensions that decide
the speed of V, M and C here (AVX2, AVX-512, AMX, native bfloat16), and the rule of
`precision.compute_dtype = "auto"`: bfloat16 where the device computes it natively (a GPU or
TPU; a CPU with AMX-BF16 or AVX512-BF16), float32 elsewhere (a CPU without them emulates
bfloat16 through float32 conversions, slower than float32 itself). Nothing here runs at import."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import NamedTuple

EXTENSIONS = {
    "avx2": "AVX2",
    "avx512f": "AVX-512",
    "avx512_bf16": "AVX512-BF16",
    "amx_tile": "AMX",
    "amx_bf16": "AMX-BF16",
}
"""/proc/cpuinfo flag -> the name a timing gives it, in the order they are listed."""

NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


class CpuInfo(NamedTuple):
    model: str
    cores: int  # the cores this process may run on
    flags: frozenset[str]
    vendor: str = ""  # /proc/cpuinfo's vendor_id: "AuthenticAMD", "GenuineIntel"
    family: int | None = None  # its "cpu family": 23 (17h) Zen 1 and 2, 25 (19h) Zen 3 and 4

    @property
    def extensions(self) -> list[str]:
        return [name for flag, name in EXTENSIONS.items() if flag in self.flags]

    def describe(self) -> str:
        """e.g. `Intel(R) Xeon(R) Processor, 2 cores, AVX2 AVX-512 AMX AMX-BF16`."""
        return f"{self.model}, {self.cores} cores, {' '.join(self.extensions) or 'no AVX2'}"

    def to_dict(self) -> dict:
        return {
            "model": self.model,
            "cores": self.cores,
            "extensions": self.extensions,
            "vendor": self.vendor,
            "family": self.family,
        }


def parse_cpuinfo(text: str, cores: int) -> CpuInfo:
    """The first processor's model name and flags of a /proc/cpuinfo text."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    model = fields.get("model name") or platform.processor() or "unknown CPU"
    family = fields.get("cpu family", "")
    return CpuInfo(
        model,
        cores,
        frozenset(fields.get("flags", "").split()),
        fields.get("vendor_id", ""),
        int(family) if family.isdigit() else None,
    )


def cpu_info() -> CpuInfo:
    """This machine's CPU (Linux: /proc/cpuinfo; elsewhere the model alone, no flags)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    path = Path("/proc/cpuinfo")
    text = path.read_text() if path.is_file() else ""
    return parse_cpuinfo(text, cores)


def resolve_compute_dtype(requested: str, backend: str, cpu: CpuInfo) -> tuple[str, str]:
    """(dtype, why) for `precision.compute_dtype = requested` on `backend` ("cpu", "gpu", ...)."""
    if requested != "auto":
        return requested, "set explicitly"
    if backend != "cpu":
        return "bfloat16", f"auto: the {backend} computes bfloat16 natively"
    native = [EXTENSIONS[f] for f in NATIVE_BF16_FLAGS if f in cpu.flags]
    if native:
        return "bfloat16", f"auto: this CPU computes bfloat16 natively ({', '.join(native)})"
    return "float32", "auto: this CPU has no native bfloat16 (no AMX-BF16 or AVX512-BF16)"


ZEN3_FAMILY = 25
"""AMD's family 19h (Zen 3 and Zen 4): the CPUs where XLA's convolutions run V's train step
faster than the patch products (0.83× the other way on a Zen 3; docs/timings.md)."""


def resolve_patch_products(requested: bool | str, backend: str, cpu: CpuInfo) -> tuple[bool, str]:
    """(patch products or not, why) for `vae.patch_products = requested`: "auto" picks, per
    CPU, the form of V's train step measured faster there (docs/timings.md): XLA's
    convolutions on AMD's family 19h (Zen 3: the products at 0.83× of them), the patch
    products elsewhere (Zen 1: 1.38× of the convolutions; the form every other machine has
    run, GPUs included)."""
    if requested != "auto":
        return bool(requested), "set explicitly"
    if backend == "cpu" and cpu.vendor == "AuthenticAMD" and cpu.family == ZEN3_FAMILY:
        return False, "auto: XLA's convolutions, faster on AMD's family 19h"
    return True, "auto: patch products"


def concrete_compute_dtype(requested: str) -> str:
    """`requested`, or what "auto" means on this process's default JAX backend and CPU."""
    if requested != "auto":
        return requested
    import jax

    return resolve_compute_dtype(requested, jax.default_backend(), cpu_info())[0]


def concrete_patch_products(requested: bool | str) -> bool:
    """`requested`, or what "auto" means on this process's default JAX backend and CPU."""
    if requested != "auto":
        return bool(requested)
    import jax

    return resolve_patch_products(requested, jax.default_backend(), cpu_info())[0]
