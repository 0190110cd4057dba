"""Pseudo-rollout generation: the one jitted generator (vmap over rollouts of a scan over time)
against (a) a Python loop over rollouts of a jitted one-rollout scan, (b) a Python loop over
rollouts and steps of a jitted single step, and (c) a batched PyTorch loop over steps (CPU,
skipped without torch). Real sizes (L 32, G 5, H 256, C* 512), 1000 rollouts of 32 and 256 steps.

Also the generator with `precision.compute_dtype=bfloat16` against float32 at T = 32
(`bf16_vs_f32_T32`), and against torch in bf16 autocast (`vs_torch_bf16_T32`). The loops (a) and (b) are timed on a subset of the rollouts and scaled to 1000 (their cost is
linear in the number of rollouts); the subset sizes are printed."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import time_call, torch_available, torch_rates_in_subprocess
from wmjax.models.controller import Controller
from wmjax.models.losses import LOG_SIGMA_MAX, LOG_SIGMA_MIN
from wmjax.models.mdn_rnn import MDNRNN, zero_carry
from wmjax.world_model.rehearsal import Snapshot, make_generator, sample_mixture

N_ROLLOUTS = 1000
LENGTHS = (32, 256)
ROLLOUT_LOOP_SUBSET = {32: 200, 256: 50}
STEP_LOOP_SUBSET = {32: 20, 256: 4}


def _snapshot(model: MDNRNN, controller: Controller) -> Snapshot:
    return Snapshot(
        model.init(jax.random.key(0), jnp.zeros((1, 2, 32)), jnp.zeros((1, 2), jnp.int32)),
        controller.init(jax.random.key(1), jnp.zeros(32), jnp.zeros(256)),
    )


def _make_single_step(model: MDNRNN, controller: Controller):
    """One rollout step (the generator's loop body) as its own jitted function."""

    @jax.jit
    def step(snapshot: Snapshot, carry, z_t, key):
        action_key, z_key = jax.random.split(key)
        h_t = carry[1]
        logits = controller.apply(snapshot.controller_params, z_t, h_t).logits
        a_t = jax.random.categorical(action_key, logits)
        outputs = model.apply(snapshot.mdn_params, h_t, a_t, method=MDNRNN.head)
        z_next = sample_mixture(z_key, outputs, 1.0)
        carry = model.apply(snapshot.mdn_params, carry, z_next, method=MDNRNN.lstm_step)
        return carry, z_next, (a_t, outputs.reward, jax.nn.sigmoid(outputs.done_logit))

    return step


def _torch_generator(snapshot: Snapshot):
    """The same recurrence in PyTorch: batched over rollouts, a Python loop over steps."""
    import torch

    params = jax.tree.map(lambda x: torch.from_numpy(np.array(x)), snapshot.mdn_params["params"])
    cparams = jax.tree.map(
        lambda x: torch.from_numpy(np.array(x)), snapshot.controller_params["params"]
    )
    lstm, head = params["lstm"], params["head"]
    L, G, A = 32, 5, 6

    def lstm_step(c, h, z):
        gates = z @ lstm["input_kernel"] + lstm["bias"] + h @ lstm["recurrent_kernel"]
        i, f, g, o = gates.chunk(4, -1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        return c, torch.sigmoid(o) * torch.tanh(c)

    def sample(h, a, n):
        out = (
            torch.cat([h, torch.nn.functional.one_hot(a, A).float()], -1) @ head["kernel"]
            + head["bias"]
        )
        gl = G * L
        pi = out[:, :gl].reshape(n, L, G)
        mu = out[:, gl : 2 * gl].reshape(n, L, G)
        log_sigma = out[:, 2 * gl : 3 * gl].reshape(n, L, G).clamp(LOG_SIGMA_MIN, LOG_SIGMA_MAX)
        component = torch.distributions.Categorical(logits=pi).sample()[..., None]
        mean, ls = mu.gather(-1, component)[..., 0], log_sigma.gather(-1, component)[..., 0]
        z = mean + torch.exp(ls) * torch.randn_like(mean)
        return z, out[:, 3 * gl], torch.sigmoid(out[:, 3 * gl + 1])

    @torch.no_grad()
    def generate(n: int, length: int):
        h = c = torch.zeros(n, 256)
        c, h = lstm_step(c, h, torch.randn(n, L))
        z, _, _ = sample(h, torch.randint(0, A, (n,)), n)
        c, h = lstm_step(c, h, z)
        alive = torch.ones(n)
        outputs = []
        for _ in range(length):
            hidden = torch.relu(
                torch.cat([z, h], -1) @ cparams["hidden"]["kernel"] + cparams["hidden"]["bias"]
            )
            logits = hidden @ cparams["actor"]["kernel"] + cparams["actor"]["bias"]
            a = torch.distributions.Categorical(logits=logits).sample()
            z_next, reward, done = sample(h, a, n)
            outputs.append((z, a, reward, done, logits, h, alive))
            alive = alive * (1 - torch.bernoulli(done))
            c, h = lstm_step(c, h, z_next)
            z = z_next
        return [torch.stack(x, 1) for x in zip(*outputs, strict=True)]

    return generate


def torch_rollouts_per_s(threads: int | None, length: int, bf16: bool = False) -> float:
    """Torch's rollouts/s for N_ROLLOUTS of `length` at `threads` (None: its default), from the
    same snapshot, under CPU bf16 autocast with `bf16`; runs in a child process."""
    import torch

    if threads is not None:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    torch_generate = _torch_generator(_snapshot(MDNRNN(), Controller()))

    def run() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            torch_generate(N_ROLLOUTS, length)

    _, torch_s = time_call(run, repeats=2)
    return N_ROLLOUTS / torch_s


def run(report) -> None:
    model, controller = MDNRNN(), Controller()
    snapshot = _snapshot(model, controller)
    generate = make_generator(model, controller)
    single_step = _make_single_step(model, controller)

    for length in LENGTHS:
        first, median = time_call(
            lambda length=length: jax.block_until_ready(
                generate(snapshot, jax.random.key(2), N_ROLLOUTS, length)
            ),
            repeats=3 if length == 32 else 2,
        )
        if length == 32:
            report("compile_s", first - median, "s")
        rollouts_per_s = N_ROLLOUTS / median
        report(f"rollouts_per_s_T{length}", rollouts_per_s, "rollouts/s")

        # (a) a Python loop over rollouts of the jitted one-rollout scan (same code, N = 1)
        subset = ROLLOUT_LOOP_SUBSET[length]
        keys = jax.random.split(jax.random.key(3), subset)

        def rollout_loop(keys=keys, length=length) -> None:
            for key in keys:
                out = generate(snapshot, key, 1, length)
            jax.block_until_ready(out)

        _, loop_s = time_call(rollout_loop, repeats=1, warmup=1)
        loop_rate = subset / loop_s
        print(f"note: rollout loop timed on {subset} rollouts, scaled to {N_ROLLOUTS}")
        report(f"rollout_loop_rollouts_per_s_T{length}", loop_rate, "rollouts/s")
        report(f"speedup_vs_rollout_loop_T{length}", rollouts_per_s / loop_rate, "x")

        # (b) a Python loop over rollouts and steps of a jitted single step
        subset = STEP_LOOP_SUBSET[length]

        def step_loop(subset=subset, length=length) -> None:
            key = jax.random.key(4)
            for _ in range(subset):
                key, seed_key = jax.random.split(key)
                carry = zero_carry((), 256)
                z = jax.random.normal(seed_key, (32,))
                for _ in range(length):
                    key, step_key = jax.random.split(key)
                    carry, z, out = single_step(snapshot, carry, z, step_key)
            jax.block_until_ready(out)

        _, step_s = time_call(step_loop, repeats=1, warmup=1)
        step_rate = subset / step_s
        print(f"note: step loop timed on {subset} rollouts, scaled to {N_ROLLOUTS}")
        report(f"step_loop_rollouts_per_s_T{length}", step_rate, "rollouts/s")
        report(f"speedup_vs_step_loop_T{length}", rollouts_per_s / step_rate, "x")

        # (c) batched PyTorch loop over steps, in a child process (default threads and 1)
        if not torch_available():
            print("note: torch is not installed; skipping vs_torch_*")
            continue
        rates = torch_rates_in_subprocess("bench.bench_rehearsal", "torch_rollouts_per_s", length)
        report(f"torch_rollouts_per_s_T{length}", rates["default"], "rollouts/s")
        report(f"torch_rollouts_per_s_1thread_T{length}", rates["1"], "rollouts/s")
        print(f"note: torch ran in a child process with {rates['threads']} threads and with 1")
        report(f"vs_torch_T{length}", rollouts_per_s / max(rates["default"], rates["1"]), "x")

    # precision.compute_dtype=bfloat16 against float32 at T = 32, the same snapshot
    rates = {}
    for dtype in ("bfloat16", "float32"):
        bf_generate = make_generator(MDNRNN(compute_dtype=dtype), Controller(compute_dtype=dtype))
        _, median = time_call(
            lambda g=bf_generate: jax.block_until_ready(
                g(snapshot, jax.random.key(2), N_ROLLOUTS, 32)
            ),
            repeats=3,
        )
        rates[dtype] = N_ROLLOUTS / median
    report("rollouts_per_s_bf16_T32", rates["bfloat16"], "rollouts/s")
    report("bf16_vs_f32_T32", rates["bfloat16"] / rates["float32"], "x")
    if torch_available():  # both sides in bf16 (torch under CPU autocast)
        torch_bf16 = torch_rates_in_subprocess(
            "bench.bench_rehearsal", "torch_rollouts_per_s", 32, True
        )
        best = max(torch_bf16["default"], torch_bf16["1"])
        report("torch_rollouts_per_s_bf16_T32", best, "rollouts/s")
        report("vs_torch_bf16_T32", rates["bfloat16"] / best, "x")
