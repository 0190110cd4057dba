"""The arithmetic of M's epoch counted from its shapes, and the CPU's float32 FMA peak, for
`continual.fraction_of_peak_*`.

M's step per segment-step (L latent, H hidden, G mixtures, A actions): the LSTM's gates
[z_t, h_t] @ W, (L + H) × 4H multiply-adds, and the MDN head [h_t, one_hot(a_t)] @ W,
(H + A) × (3GL + 2) multiply-adds; 2 FLOPs each. A train step costs 3 forwards (the backward
pass is about twice the forward's matmuls). Elementwise work (gates' nonlinearities, the
mixture's logsumexp, Adam) is not counted: the count is the matmuls', the part a vector unit's
FMAs can do.

Peak: cores × 2 FMA units × float32 lanes (16 with AVX-512, 8 with AVX2, 4 otherwise) × 2 FLOPs
× the clock /proc/cpuinfo reports (`cpu MHz`, the current clock, not the turbo maximum). AMX's
bfloat16 tiles are not counted: the fraction is against the vector FMA peak.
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


def clock_ghz(cpuinfo: str | None = None) -> float:
    text = Path("/proc/cpuinfo").read_text() if cpuinfo is None else cpuinfo
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "cpu MHz":
            return float(value) / 1000
    raise RuntimeError("no 'cpu MHz' in /proc/cpuinfo")


def fp32_lanes(cpu: CpuInfo) -> int:
    return 16 if "avx512f" in cpu.flags else 8 if "avx2" in cpu.flags else 4


def fma_peak_flops(cpu: CpuInfo, ghz: float) -> float:
    """FLOP/s of the float32 FMA units of `cpu.cores` cores at `ghz`."""
    return cpu.cores * 2 * fp32_lanes(cpu) * 2 * ghz * 1e9
