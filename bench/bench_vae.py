"""V's training step at B = 32 on this machine: the fast formulation against the plain flax one
(same parameters), and against a PyTorch reference of the same network and step.

"fast" is the fast formulation in the form a run trains it on this machine
(`vae.patch_products = auto`: XLA's convolutions on AMD's family 19h, patch products elsewhere).

Metrics: compile_s_{fast,plain} (first call: trace + compile + one step), train_images_per_s_
{fast,plain} (median step), speedup_fast_vs_plain (target >= 3), train_images_per_s_patches,
train_images_per_s_xla_conv and patches_vs_xla_conv (the fast formulation's stride-1 convs as
patch products, and left to XLA's convolution under the gradient), train_gflops_fast (V's own FLOPs per image,
`bench.flops`, at the fast rate), fraction_of_peak (of the cores' float32 FMA peak),
gemm_gflops (a 2048² float32 matrix product measured in the same run) and fraction_of_gemm
(the fast step's FLOP rate against it), and, when torch is installed,
torch_train_images_per_s (default threads), torch_train_images_per_s_1thread, fast_vs_torch
(target >= 1.5, against the better of torch's two thread settings; torch's blocks and the fast
JAX step's are timed in turn, and the ratio is the median of the rounds' ratios; its
fast_vs_torch_ci_low / _ci_high are the median's order-statistic interval, `bench.common.
median_interval`), train_images_per_s_bf16
and bf16_vs_f32 (the fast step with `precision.compute_dtype=bfloat16` against float32), and
torch_train_images_per_s_bf16 / fast_vs_torch_bf16 (both sides in bf16: torch under CPU autocast,
the better of its two thread settings, timed in turn the same way). The JAX steps are
timed interleaved, so background load hits both alike; torch runs in a child process, so its
idle-spinning OpenMP threads do not slow the JAX timings.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable

import jax
import numpy as np

from bench.common import (
    TorchChild,
    interleaved_against_torch,
    report_ratio,
    time_call,
    torch_available,
)
from wmjax.config import VAEConfig
from wmjax.infra.hardware import concrete_patch_products
from wmjax.models.losses import KL_TOLERANCE
from wmjax.models.vae import VAE
from wmjax.world_model.train_vae import (
    init_vae_train_state,
    make_vae_optimizer,
    make_vae_train_step,
    training_state,
)

BATCH = 32
REPEATS = 7  # timed steps per formulation (per round, see _interleaved_medians)
ROUNDS = 3
TORCH_ROUNDS = 11  # rounds of torch's and JAX's blocks in turn (interleaved_against_torch)


def _frames(seed: int = 0) -> np.ndarray:
    """A fixed uint8 batch (B, 64, 64, 3) of smooth random images."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0, 255, size=(BATCH, 8, 8, 3))
    return np.repeat(np.repeat(coarse, 8, axis=1), 8, axis=2).astype(np.uint8)


def _jax_step(
    formulation: str, compute_dtype: str = "float32", patches: bool = True
) -> tuple[float, Callable[[], None]]:
    """(first-call seconds, a callable running one blocking train step) for a formulation."""
    cfg = VAEConfig(formulation=formulation)
    model = VAE(
        latent_dim=cfg.latent_dim,
        formulation=formulation,
        compute_dtype=compute_dtype,
        patches=patches,
    )
    optimizer = make_vae_optimizer(cfg.learning_rate)
    step = make_vae_train_step(model, optimizer, KL_TOLERANCE)
    state = training_state(model, init_vae_train_state(model, optimizer, jax.random.PRNGKey(0)))
    frames = _frames()
    holder = {"state": state}

    def run() -> None:
        holder["state"], metrics = step(holder["state"], frames)
        jax.block_until_ready(metrics)

    first, _ = time_call(run, repeats=1, warmup=1)
    return first, run


def _interleaved_medians(runs: dict[str, Callable[[], None]]) -> dict[str, float]:
    """Median seconds per call of each runner, alternating runners step by step."""
    durations: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(ROUNDS * REPEATS):
        for name, run in runs.items():
            start = time.perf_counter()
            run()
            durations[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in durations.items()}


def torch_vae_step(bf16: bool = False) -> Callable[[], None]:
    """One step of the same VAE training (Adam, Ha's loss with KL floor) in PyTorch, on the
    same batch; with `bf16` the forward pass runs under CPU autocast (convs and linears in
    bfloat16, float32 parameters and Adam state) and the loss in float32, like
    `precision.compute_dtype`. Built in `TorchChild`'s process."""
    import torch
    from torch import nn

    torch.manual_seed(0)

    class TorchVAE(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoder = nn.Sequential(
                nn.Conv2d(3, 32, 4, 2), nn.ReLU(), nn.Conv2d(32, 64, 4, 2), nn.ReLU(),
                nn.Conv2d(64, 128, 4, 2), nn.ReLU(), nn.Conv2d(128, 256, 4, 2), nn.ReLU(),
                nn.Flatten(),
            )  # fmt: skip
            self.mu, self.logvar = nn.Linear(1024, 32), nn.Linear(1024, 32)
            self.decoder_dense = nn.Linear(32, 1024)
            self.decoder = nn.Sequential(
                nn.ConvTranspose2d(1024, 128, 5, 2), nn.ReLU(),
                nn.ConvTranspose2d(128, 64, 5, 2), nn.ReLU(),
                nn.ConvTranspose2d(64, 32, 6, 2), nn.ReLU(),
                nn.ConvTranspose2d(32, 3, 6, 2), nn.Sigmoid(),
            )  # fmt: skip

        def forward(self, x):
            h = self.encoder(x)
            mu, logvar = self.mu(h), self.logvar(h)
            z = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)
            return self.decoder(self.decoder_dense(z).view(-1, 1024, 1, 1)), mu, logvar

    model = TorchVAE()
    assert sum(p.numel() for p in model.parameters()) == 4_348_547
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    images = torch.from_numpy(_frames().astype(np.float32) / 255.0).permute(0, 3, 1, 2)
    images = images.contiguous()

    def run() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            reconstruction, mu, logvar = model(images)
        reconstruction, mu, logvar = reconstruction.float(), mu.float(), logvar.float()
        reconstruction_b = ((reconstruction - images) ** 2).sum(dim=(1, 2, 3))
        kl_b = -0.5 * (1 + logvar - mu**2 - logvar.exp()).sum(dim=1)
        loss = (reconstruction_b + kl_b.clamp(min=KL_TOLERANCE)).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return run


def _fraction_of_peak(report: Callable[[str, float, str], None], images_per_s: float) -> None:
    """V's FLOP rate at `images_per_s` against the FMA peak and a matrix product measured now."""
    from bench.flops import (
        clock_ghz,
        fma_peak_flops,
        gemm_flops,
        is_zen1,
        vae_train_flops_per_image,
    )
    from wmjax.infra.hardware import cpu_info

    cpu, zen1 = cpu_info(), is_zen1()
    rate = images_per_s * vae_train_flops_per_image()
    peak, gemm = fma_peak_flops(cpu, clock_ghz(), zen1), gemm_flops()
    report("train_gflops_fast", rate / 1e9, "GFLOP/s")
    report("fraction_of_peak", rate / peak, "x")
    report("gemm_gflops", gemm / 1e9, "GFLOP/s")
    report("fraction_of_gemm", rate / gemm, "x")
    print(
        f"note: V's train step {vae_train_flops_per_image() / 1e6:.1f} MFLOP per image; peak "
        f"{peak / 1e9:.1f} GFLOP/s ({cpu.describe()}{', Zen 1: 128-bit FMA units' if zen1 else ''}"
        f", {clock_ghz():.3f} GHz); a 2048² float32 product reached {gemm / peak:.2f} of it"
    )


def run(report: Callable[[str, float, str], None]) -> None:
    print(f"note: load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at the start")
    # "fast" is the form a run trains V in on this machine (`vae.patch_products = auto`)
    products = concrete_patch_products("auto")
    print(f"note: a run on this CPU trains V {'in patch products' if products else 'in XLA convs'}")
    fast = "products" if products else "xla_conv"
    steps = {
        "products": _jax_step("fast"),
        "plain": _jax_step("plain"),
        "xla_conv": _jax_step("fast", patches=False),
        "bf16": _jax_step("fast", "bfloat16", patches=products),
    }
    compile_fast, step_fast = steps[fast]
    report("compile_s_fast", compile_fast, "s")
    report("compile_s_plain", steps["plain"][0], "s")
    medians = _interleaved_medians({name: step for name, (_, step) in steps.items()})
    medians["fast"] = medians[fast]
    fast_rate, plain_rate = BATCH / medians["fast"], BATCH / medians["plain"]
    report("train_images_per_s_fast", fast_rate, "images/s")
    report("train_images_per_s_plain", plain_rate, "images/s")
    report("speedup_fast_vs_plain", fast_rate / plain_rate, "x")
    report("train_images_per_s_xla_conv", BATCH / medians["xla_conv"], "images/s")
    report("train_images_per_s_patches", BATCH / medians["products"], "images/s")
    report("patches_vs_xla_conv", medians["xla_conv"] / medians["products"], "x")
    report("train_images_per_s_bf16", BATCH / medians["bf16"], "images/s")
    report("bf16_vs_f32", medians["fast"] / medians["bf16"], "x")
    _fraction_of_peak(report, fast_rate)

    if not torch_available():
        print("note: torch is not installed; skipping the PyTorch reference (pip install torch)")
        return
    # torch's step and the fast JAX step timed block by block in turn (bench.common)
    with TorchChild("bench.bench_vae", "torch_vae_step") as child:
        timed = interleaved_against_torch(step_fast, child, rounds=TORCH_ROUNDS, repeats=REPEATS)
    report("torch_train_images_per_s", BATCH / timed["torch_default"], "images/s")
    report("torch_train_images_per_s_1thread", BATCH / timed["torch_1"], "images/s")
    print(
        f"note: torch ran in a child process with {child.threads} threads (its default) and "
        f"with 1, in turn with the fast JAX step ({BATCH / timed['jax']:.0f} images/s in those "
        f"rounds); per-round ratios {', '.join(f'{r:.2f}' for r in timed['ratios'])}; load "
        f"average {os.getloadavg()[0]:.1f} (the machine has {os.cpu_count()} cores)"
    )
    # against torch's better setting: under background load its 2 OpenMP threads can collapse
    report_ratio(report, "fast_vs_torch", timed)

    # both sides in bf16: JAX's fast step with compute_dtype=bfloat16 against torch's autocast
    with TorchChild("bench.bench_vae", "torch_vae_step", True) as child:
        # fewer: torch's bf16 step is 20x slower than float32 on a CPU without native bf16
        timed = interleaved_against_torch(steps["bf16"][1], child, rounds=3, repeats=3)
    best_torch_bf16 = min(timed["torch_default"], timed["torch_1"])
    report("torch_train_images_per_s_bf16", BATCH / best_torch_bf16, "images/s")
    report_ratio(report, "fast_vs_torch_bf16", timed)
