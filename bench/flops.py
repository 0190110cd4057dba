"""The arithmetic of M's epoch and of V's train step counted from their shapes, and the CPU's
float32 FMA peak, for `continual.fraction_of_peak_*` and `vae.fraction_of_peak`.

M's step per segment-step (L latent, H hidden, G mixtures, A actions): the LSTM's gates
[z_t, h_t] @ W, (L + H) × 4H multiply-adds, and the MDN head [h_t, one_hot(a_t)] @ W,
(H + A) × (3GL + 2) multiply-adds; 2 FLOPs each. A train step costs 3 forwards (the backward
pass is about twice the forward's matmuls). Elementwise work (gates' nonlinearities, the
mixture's logsumexp, Adam) is not counted: the count is the matmuls', the part a vector unit's
FMAs can do.

V's step per image: each conv's output positions × k² × C_in × C_out multiply-adds, each
transposed conv's input positions × k² × C_in × C_out, and the three dense layers; 2 FLOPs each,
3 forwards for a train step (the backward's input and kernel gradients each cost about a
forward). These are the network's own multiply-adds (what torch's convolutions compute), not
the fast formulation's: its phase convs pad the 5×5 kernels to 6×6 and do about 10% more.

Peak: cores × 2 FMA units × float32 lanes (16 with AVX-512, 8 with AVX2, 4 otherwise, and 4 on
AMD's Zen 1, whose FMA units are 128 bits wide and split an AVX2 instruction in two) × 2 FLOPs
× the clock /proc/cpuinfo reports (`cpu MHz`, the current clock, not the turbo maximum). AMX's
bfloat16 tiles are not counted: the fraction is against the vector FMA peak. A machine shared
with other guests may give less than its peak to a large matrix product: `gemm_flops` measures
what it gives, in the same run.
"""

from __future__ import annotations

from pathlib import Path

from wmjax.infra.hardware import CpuInfo


def mdn_forward_flops_per_step(latent: int, hidden: int, mixtures: int, actions: int) -> int:
    lstm = (latent + hidden) * 4 * hidden
    head = (hidden + actions) * (3 * mixtures * latent + 2)
    return 2 * (lstm + head)


def epoch_flops(config, *, with_rehearsal: bool) -> float:
    """Matmul FLOPs of one member's M epoch as the loop runs it: `batches_per_epoch` train
    steps on real (and, with rehearsal, simulated) segments, then the test loss of every task."""
    mdn, rehearsal = config.mdn, config.rehearsal
    latent = config.vae.latent_dim
    per_step = mdn_forward_flops_per_step(latent, mdn.hidden_size, mdn.n_mixtures, 6)
    rows = rehearsal.real_per_batch + (rehearsal.sim_per_batch if with_rehearsal else 0)
    train = 3 * per_step * rows * mdn.seq_len * mdn.batches_per_epoch
    score = per_step * mdn.eval_segments * mdn.seq_len * len(config.tasks)
    return float(train + score)


def vae_forward_flops_per_image(latent: int = 32) -> int:
    """FLOPs of V's forward pass for one 64×64 image, from `wmjax.models.vae`'s shapes."""
    from wmjax.models.vae import (
        DECODER_LAYERS,
        ENCODER_FILTERS,
        ENCODER_KERNEL,
        IMAGE_SHAPE,
        STRIDE,
    )

    size, channels, macs = IMAGE_SHAPE[0], IMAGE_SHAPE[2], 0
    for filters in ENCODER_FILTERS:
        size = (size - ENCODER_KERNEL) // STRIDE + 1
        macs += size * size * ENCODER_KERNEL**2 * channels * filters
        channels = filters
    flat = size * size * channels
    macs += 2 * flat * latent + latent * flat  # μ, log σ², and the decoder's dense layer
    size, channels = 1, flat
    for filters, kernel in DECODER_LAYERS:
        macs += size * size * kernel**2 * channels * filters
        size, channels = STRIDE * (size - 1) + kernel, filters
    return 2 * macs


def vae_train_flops_per_image(latent: int = 32) -> int:
    """FLOPs of V's train step per image: 3 forwards (module docstring)."""
    return 3 * vae_forward_flops_per_image(latent)


def gemm_flops(size: int = 2048, repeats: int = 5) -> float:
    """FLOP/s of a float32 size×size matrix product under `jax.jit` on this machine now (the
    median of `repeats`): the practical ceiling of the matmuls it runs."""
    import jax
    import jax.numpy as jnp

    from bench.common import time_call

    a = jax.random.normal(jax.random.PRNGKey(0), (size, size), jnp.float32)
    product = jax.jit(lambda x: x @ x)
    _, median = time_call(lambda: jax.block_until_ready(product(a)), repeats=repeats, warmup=2)
    return 2 * size**3 / median


def _cpuinfo_field(name: str, cpuinfo: str | None = None) -> str | None:
    text = Path("/proc/cpuinfo").read_text() if cpuinfo is None else cpuinfo
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == name:
            return value.strip()
    return None


def is_zen1(cpuinfo: str | None = None) -> bool:
    """AMD family 17h below model 30h (Zen 1 and Zen+: 128-bit FMA units)."""
    family, model = _cpuinfo_field("cpu family", cpuinfo), _cpuinfo_field("model", cpuinfo)
    vendor = _cpuinfo_field("vendor_id", cpuinfo)
    if vendor != "AuthenticAMD" or family is None or model is None:
        return False
    return int(family) == 0x17 and int(model) < 0x30


def clock_ghz(cpuinfo: str | None = None) -> float:
    text = Path("/proc/cpuinfo").read_text() if cpuinfo is None else cpuinfo
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "cpu MHz":
            return float(value) / 1000
    raise RuntimeError("no 'cpu MHz' in /proc/cpuinfo")


def fp32_lanes(cpu: CpuInfo, zen1: bool = False) -> int:
    """float32 lanes per FMA unit (a Zen 1's AVX2 runs in two 128-bit halves)."""
    if zen1:
        return 4
    return 16 if "avx512f" in cpu.flags else 8 if "avx2" in cpu.flags else 4


def fma_peak_flops(cpu: CpuInfo, ghz: float, zen1: bool | None = None) -> float:
    """FLOP/s of the float32 FMA units of `cpu.cores` cores at `ghz` (`zen1`: None reads
    /proc/cpuinfo)."""
    zen1 = is_zen1() if zen1 is None else zen1
    return cpu.cores * 2 * fp32_lanes(cpu, zen1) * 2 * ghz * 1e9
