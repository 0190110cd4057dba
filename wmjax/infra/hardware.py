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

    @property
    def extensions(self) -> list[str]:
        return [name for flag, name in EXTENSIONS.items() if flag in self.flags]

    def describe(self) -> str:
        """e.g. `Intel(R) Xeon(R) Processor, 2 cores, AVX2 AVX-512 AMX AMX-BF16`."""
        return f"{self.model}, {self.cores} cores, {' '.join(self.extensions) or 'no AVX2'}"

    def to_dict(self) -> dict:
        return {"model": self.model, "cores": self.cores, "extensions": self.extensions}


def parse_cpuinfo(text: str, cores: int) -> CpuInfo:
    """The first processor's model name and flags of a /proc/cpuinfo text."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    model = fields.get("model name") or platform.processor() or "unknown CPU"
    return CpuInfo(model, cores, frozenset(fields.get("flags", "").split()))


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


def concrete_compute_dtype(requested: str) -> str:
    """`requested`, or what "auto" means on this process's default JAX backend and CPU."""
    if requested != "auto":
        return requested
    import jax

    return resolve_compute_dtype(requested, jax.default_backend(), cpu_info())[0]
