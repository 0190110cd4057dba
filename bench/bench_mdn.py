"""M training throughput: the jitted MDN-RNN step (z drawn in the step, clipped Adam) at T = 32,
B = 16 and 32, against the same network and step in PyTorch on the CPU (skipped without torch),
and the step with `precision.compute_dtype=bfloat16` against float32 (`bf16_vs_f32`, B = 16) and
against torch in bf16 autocast (`vs_torch_bf16_B16`). Each `vs_torch_*` ratio comes with
`vs_torch_*_ci_low` and `_ci_high`: the order-statistic interval of the median of its rounds'
ratios (`bench.common.median_interval`)."""

from __future__ import annotations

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
from wmjax.models.mdn_rnn import MDNRNN
from wmjax.world_model.batches import MDNBatch
from wmjax.world_model.train_mdn import init_mdn_state, make_mdn_optimizer, make_mdn_train_step

T, L, G, A, H = 32, 32, 5, 6, 256
STEPS_PER_CALL = 10


def _batch(batch_size: int, seed: int = 0) -> MDNBatch:
    rng = np.random.default_rng(seed)
    return MDNBatch(
        mu=rng.normal(size=(batch_size, T, L)).astype(np.float16),
        logvar=np.full((batch_size, T, L), -2.0, np.float16),
        actions=rng.integers(0, A, size=(batch_size, T)).astype(np.int32),
        rewards=rng.choice([-1.0, 0.0, 1.0], size=(batch_size, T)).astype(np.float32),
        dones=(rng.uniform(size=(batch_size, T)) < 0.01).astype(np.float32),
        mask=np.ones((batch_size, T), np.float32),
    )


def _jax_unit(batch_size: int, compute_dtype: str = "float32") -> tuple[float, Callable[[], None]]:
    """(compile seconds, a callable running STEPS_PER_CALL blocking train steps) of the jitted
    train step."""
    model = MDNRNN(
        latent_dim=L, hidden_size=H, n_mixtures=G, n_actions=A, compute_dtype=compute_dtype
    )
    optimizer = make_mdn_optimizer(1e-3, 1.0)
    train_step = make_mdn_train_step(model, optimizer)
    state = init_mdn_state(model, optimizer, jax.random.key(0), seq_len=T)
    batch = jax.device_put(_batch(batch_size))
    keys = jax.random.split(jax.random.key(1), STEPS_PER_CALL)

    start = time.perf_counter()
    jax.block_until_ready(train_step.lower(state, batch, keys[0]).compile())
    compile_s = time.perf_counter() - start

    def run() -> None:
        nonlocal state
        for key in keys:
            state, metrics = train_step(state, batch, key)
        jax.block_until_ready(metrics)

    return compile_s, run


def _jax_steps_per_s(batch_size: int, compute_dtype: str = "float32") -> tuple[float, float]:
    """(compile seconds, steps per second) of the jitted train step."""
    compile_s, run = _jax_unit(batch_size, compute_dtype)
    _, median = time_call(run, repeats=7, warmup=2)
    return compile_s, STEPS_PER_CALL / median


def _torch_step_factory(batch_size: int, bf16: bool = False) -> Callable[[], None]:
    """The same network, loss and clipped-Adam step in PyTorch (CPU); with `bf16` the LSTM and
    the head run under CPU autocast (bfloat16 inputs, float32 parameters) and the loss in
    float32, like `precision.compute_dtype=bfloat16`."""
    import torch

    torch.manual_seed(0)
    lstm = torch.nn.LSTM(L, H, batch_first=True)
    head = torch.nn.Linear(H + A, 3 * G * L + 2)
    parameters = [*lstm.parameters(), *head.parameters()]
    optimizer = torch.optim.Adam(parameters, lr=1e-3)
    batch = _batch(batch_size)
    mu = torch.from_numpy(batch.mu)
    logvar = torch.from_numpy(batch.logvar)
    actions = torch.nn.functional.one_hot(torch.from_numpy(batch.actions).long(), A).float()
    rewards, dones, mask = (torch.from_numpy(x) for x in (batch.rewards, batch.dones, batch.mask))
    log_sqrt_2pi = 0.5 * float(np.log(2 * np.pi))

    def step() -> None:
        z = mu.float() + torch.exp(0.5 * logvar.float()) * torch.randn(batch_size, T, L)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            h, _ = lstm(z)
            out = head(torch.cat([h, actions], -1))
        out = out.float()
        gl = G * L
        pi = out[..., :gl].reshape(batch_size, T, L, G)
        means = out[..., gl : 2 * gl].reshape(batch_size, T, L, G)
        log_sigma = out[..., 2 * gl : 3 * gl].reshape(batch_size, T, L, G).clamp(-10.0, 10.0)
        target = z[:, 1:, :, None]
        log_normal = (
            -0.5 * ((target - means[:, :-1]) * torch.exp(-log_sigma[:, :-1])) ** 2
            - log_sigma[:, :-1]
            - log_sqrt_2pi
        )
        log_mix = torch.logsumexp(torch.log_softmax(pi[:, :-1], -1) + log_normal, -1)
        gmm = (-log_mix.mean(-1) * mask[:, 1:]).sum() / mask[:, 1:].sum().clamp(min=1)
        reward = (((out[..., gl * 3] - rewards) ** 2) * mask).sum() / mask.sum().clamp(min=1)
        done = torch.nn.functional.binary_cross_entropy_with_logits(
            out[..., gl * 3 + 1], dones, weight=mask, reduction="sum"
        ) / mask.sum().clamp(min=1)
        loss = (gmm + reward + done) / 3
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(parameters, 1.0)
        optimizer.step()

    return step


def torch_unit(batch_size: int, bf16: bool = False) -> Callable[[], None]:
    """STEPS_PER_CALL of torch's train steps, in bf16 autocast with `bf16`; built in
    `TorchChild`'s process."""
    torch_step = _torch_step_factory(batch_size, bf16)

    def run_torch() -> None:
        for _ in range(STEPS_PER_CALL):
            torch_step()

    return run_torch


def _against_torch(jax_unit: Callable[[], None], batch_size: int, bf16: bool = False) -> dict:
    """Torch's steps (its default threads, then 1) and JAX's, timed block by block in turn."""
    with TorchChild("bench.bench_mdn", "torch_unit", batch_size, bf16) as child:
        timed = interleaved_against_torch(jax_unit, child, rounds=9, repeats=5)
    print(
        f"note: B = {batch_size}{' bf16' if bf16 else ''}: torch in a child process with "
        f"{child.threads} threads and with 1, in turn with JAX ({STEPS_PER_CALL / timed['jax']:.1f}"
        f" steps/s in those rounds); per-round ratios "
        f"{', '.join(f'{r:.2f}' for r in timed['ratios'])}"
    )
    return timed


def run(report) -> None:
    """Torch runs in a child process with its default threads and with 1, timed block by block
    in turn with JAX, so the machine's drift hits both sides of each ratio alike; the ratio is
    the median over rounds of JAX's rate against torch's better setting that round."""
    for batch_size in (16, 32):
        compile_s, unit = _jax_unit(batch_size)
        _, median = time_call(unit, repeats=7, warmup=2)
        report(f"train_steps_per_s_B{batch_size}", STEPS_PER_CALL / median, "steps/s")
        if batch_size == 16:
            report("compile_s", compile_s, "s")
        if not torch_available():
            print("note: torch is not installed; skipping the PyTorch reference (vs_torch_*)")
            continue
        timed = _against_torch(unit, batch_size)
        rate = STEPS_PER_CALL / timed["torch_default"]
        report(f"torch_train_steps_per_s_B{batch_size}", rate, "steps/s")
        rate = STEPS_PER_CALL / timed["torch_1"]
        report(f"torch_train_steps_per_s_1thread_B{batch_size}", rate, "steps/s")
        report_ratio(report, f"vs_torch_B{batch_size}", timed)
    # precision.compute_dtype=bfloat16 against float32 at B = 16, timed back to back
    _, bf16 = _jax_steps_per_s(16, "bfloat16")
    _, f32 = _jax_steps_per_s(16)
    report("train_steps_per_s_bf16_B16", bf16, "steps/s")
    report("bf16_vs_f32", bf16 / f32, "x")
    if torch_available():  # both sides in bf16 (torch under CPU autocast), B = 16
        _, unit = _jax_unit(16, "bfloat16")
        try:
            timed = _against_torch(unit, 16, bf16=True)
        except RuntimeError as error:  # oneDNN's bf16 LSTM needs AVX-512
            print(f"note: torch's bf16 LSTM did not run on this CPU ({error})")
            return
        best = min(timed["torch_default"], timed["torch_1"])
        report("torch_train_steps_per_s_bf16_B16", STEPS_PER_CALL / best, "steps/s")
        report_ratio(report, "vs_torch_bf16_B16", timed)
