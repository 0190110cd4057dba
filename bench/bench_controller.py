"""Section `controller`: C's A2C throughput and a learning check on riverraid.

The paper's C (A2CConfig defaults: 16 envs, 5-step rollouts, 512 hidden units, RMSprop 1e-4,
clip 5) on features of a freshly initialised V (Ha's VAE, L = 32) and M (LSTM 256), both frozen
and untrained: z is a fixed random conv projection of the frame and h a random recurrent
summary of it. That keeps the check about C alone (nothing learned elsewhere helps it) and
spends the whole budget on C; a trained V would only give C better features.

Metrics:
- `a2c_frames_per_s`: frames (agent steps of one env) per second of the whole training loop:
  env stepping on the host, acting (V + M + C, one jitted call per step) and the A2C updates;
  measured over the learning run below, after a short warm-up that compiles everything.
- `learned_median_score`: median raw score of the episodes that ended in the last quarter of
  C's LEARN_FRAMES frames of training (design §4's metric over that window).
- `random_median_score`: median raw score of every episode of design §1's random data policy
  (repeat probability 0.5) on the same 16 envs (same reset seeds) for the same number of frames.
- `learned_vs_random`: their ratio (target >= 1.2).
- `env_only_frames_per_s`: the same 16 riverraid envs (one lockstep `VectorAtari`, its default
  threads) stepped with random actions and nothing else: the emulators' ceiling on this machine.
- `a2c_vs_env_only`: `a2c_frames_per_s` / `env_only_frames_per_s` (target >= 0.75).
- `cores_busy`: the learning run's CPU seconds (every thread of the process: the emulators,
  XLA's and Python's) over its wall seconds × the cores; 1.0 is both cores busy throughout, so
  what the loop leaves idle is 1 - `cores_busy`.
- `lockstep_frames_per_s`, `env_groups_frames_per_s`, `xla_frames_per_s` and the ratios
  `env_groups_vs_lockstep`, `xla_vs_lockstep`: C's whole loop (acting and updates) per way of
  stepping the envs: from Python in lockstep (`a2c.acting="host"`, `env_groups=1`), from Python
  in two double-buffered env groups (`env_groups=2`), and from inside XLA (`acting="xla"`:
  rollout and update one jitted program over ale-py's XLA env step); alternated over
  SHORT_FRAMES each, twice, best of each; `best_acting_vs_env_only`, the fastest of them
  against the env alone; and `<mode>_cpu_ceiling_frames_per_s`, cores / the CPU seconds (all
  threads) per frame of that loop: what perfect overlap of the same work could reach.
- `side_by_side_bound_E8`, `side_by_side_bound_E16` (and `envs16_frames_per_s`,
  `envs32_frames_per_s`): C's loop with twice the envs against once (8: the cpu preset's, 16:
  the paper's), the upper bound of training two members' C's side by side in one batch of envs.
- `uniform_median_score`, `learned_vs_uniform`: context, not a target. C starts near-uniform
  (head kernels scaled by 1e-3, logits within ~1e-3 of 0), and a uniform i.i.d. policy already
  scores well above the repeat-0.5 data policy on riverraid (it swerves into the banks less), so
  this ratio is the part of the gain that C learned: the uniform policy (repeat probability 0)
  on the same envs for LEARN_FRAMES // 2 frames (its episodes still outnumber the learned run's
  last-quarter episodes).
"""

from __future__ import annotations

import dataclasses
import os
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.config import A2CConfig, VAEConfig
from wmjax.controller import make_controller_trainer, random_policy_episodes, train_controller
from wmjax.controller.a2c import env_seeds
from wmjax.controller.reward import median_reward_windows
from wmjax.data.envs import VectorAtari
from wmjax.models.mdn_rnn import MDNRNN
from wmjax.models.vae import init_vae_params
from wmjax.world_model.train_vae import make_vae

GAME = "riverraid"
LEARN_FRAMES = 300_000  # about 8 minutes of training on this 2-core machine
WARMUP_FRAMES = 800
SHORT_FRAMES = 30_000  # each timing of one way of stepping the envs
LAST_FRACTION = 0.25  # the learned median uses the episodes ending in this last share
SEED = 0


def run(report) -> None:
    a2c = A2CConfig()
    vae = make_vae(VAEConfig())
    mdn = MDNRNN()
    vae_params = init_vae_params(vae, jax.random.PRNGKey(SEED))
    mdn_params = mdn.init(
        jax.random.key(SEED + 1), jnp.zeros((1, 2, vae.latent_dim)), jnp.zeros((1, 2), jnp.int32)
    )
    trainer = make_controller_trainer(a2c, vae, mdn)
    initial = trainer.init(jax.random.key(SEED + 2))

    start = time.perf_counter()
    train_controller(
        trainer,
        initial,
        GAME,
        vae_params,
        mdn_params,
        seed=SEED,
        frames=WARMUP_FRAMES,
        progress=False,
    )
    report("warmup_s", time.perf_counter() - start, "s")

    start, cpu_start = time.perf_counter(), time.process_time()
    _, episodes = train_controller(
        trainer,
        initial,
        GAME,
        vae_params,
        mdn_params,
        seed=SEED,
        frames=LEARN_FRAMES,
        progress=True,
    )
    elapsed = time.perf_counter() - start
    cpu_s = time.process_time() - cpu_start  # every thread: the emulators', XLA's, Python's
    report("a2c_frames_per_s", LEARN_FRAMES / elapsed, "frames/s")
    report("cores_busy", cpu_s / (elapsed * (os.cpu_count() or 1)), "x")

    windows = median_reward_windows(episodes, LEARN_FRAMES // 8, LEARN_FRAMES)
    for end, median, count in zip(
        windows.end_frame, windows.median_raw_score, windows.n_episodes, strict=True
    ):
        print(f"  frames <= {end:>7}: median raw score {median:7.1f} over {count} episodes")
    last = episodes.frame > (1.0 - LAST_FRACTION) * LEARN_FRAMES
    learned = float(np.median(episodes.raw_score[last]))
    print(f"  learned: {int(last.sum())} episodes in the last {LAST_FRACTION:.0%} of frames")

    start = time.perf_counter()
    random_log = random_policy_episodes(GAME, LEARN_FRAMES, n_envs=a2c.n_envs, seed=SEED)
    random = float(np.median(random_log.raw_score))
    print(
        f"  random policy: {len(random_log.frame)} episodes, "
        f"{LEARN_FRAMES / (time.perf_counter() - start):.0f} frames/s"
    )

    uniform_log = random_policy_episodes(
        GAME, LEARN_FRAMES // 2, n_envs=a2c.n_envs, seed=SEED, repeat_prob=0.0
    )
    uniform = float(np.median(uniform_log.raw_score))
    print(f"  uniform policy: {len(uniform_log.frame)} episodes")

    env_only = _env_only_frames_per_s(a2c.n_envs, LEARN_FRAMES // 4)
    report("env_only_frames_per_s", env_only, "frames/s")
    report("a2c_vs_env_only", (LEARN_FRAMES / elapsed) / env_only, "x")
    best = _acting_modes(report, a2c, vae, mdn, vae_params, mdn_params)
    report("best_acting_vs_env_only", max(best.values()) / env_only, "x")
    _side_by_side_bound(report, a2c, vae, mdn, vae_params, mdn_params)

    report("learned_median_score", learned, "score")
    report("random_median_score", random, "score")
    report("learned_vs_random", learned / random, "x")
    report("uniform_median_score", uniform, "score")
    report("learned_vs_uniform", learned / uniform, "x")


def _env_only_frames_per_s(n_envs: int, frames: int) -> float:
    rng = np.random.default_rng(SEED)
    with VectorAtari(GAME, n_envs) as env:
        env.reset(env_seeds(SEED, n_envs))
        steps = frames // n_envs
        start = time.perf_counter()
        for _ in range(steps):
            env.step(rng.integers(0, 6, n_envs, dtype=np.int32))
        return steps * n_envs / (time.perf_counter() - start)


def _acting_modes(report, a2c, vae, mdn, vae_params, mdn_params) -> None:
    """C's whole loop per way of stepping the envs, alternated, best of two runs each."""
    modes = {"lockstep": ("host", 1), "env_groups": ("host", 2), "xla": ("xla", 1)}
    trainers = {
        name: make_controller_trainer(
            dataclasses.replace(a2c, acting=acting, env_groups=groups), vae, mdn
        )
        for name, (acting, groups) in modes.items()
    }

    cpu_per_frame: dict[str, list[float]] = {name: [] for name in modes}

    def run(trainer, frames: int, name: str | None = None) -> float:
        rate, cpu_s = _timed_loop(trainer, vae_params, mdn_params, frames)
        if name is not None:
            cpu_per_frame[name].append(cpu_s)
        return rate

    for trainer in trainers.values():  # compile each first
        run(trainer, WARMUP_FRAMES)
    rates: dict[str, list[float]] = {name: [] for name in modes}
    for _ in range(2):
        for name, trainer in trainers.items():
            rates[name].append(run(trainer, SHORT_FRAMES, name))
    best = {name: max(r) for name, r in rates.items()}
    for name, rate in best.items():
        report(f"{name}_frames_per_s", rate, "frames/s")
    report("env_groups_vs_lockstep", best["env_groups"] / best["lockstep"], "x")
    report("xla_vs_lockstep", best["xla"] / best["lockstep"], "x")
    # No schedule of the same work beats (cores / CPU seconds per frame): the loop's ceiling
    for name in modes:
        ceiling = (os.cpu_count() or 1) / min(cpu_per_frame[name])
        report(f"{name}_cpu_ceiling_frames_per_s", ceiling, "frames/s")
    return best


def _side_by_side_bound(report, a2c, vae, mdn, vae_params, mdn_params) -> None:
    """The most that training two members' C's side by side (one batch of envs, one jitted
    act/update over both) could gain: C's loop with twice the envs against once, same network.
    Two members stacked would do the same env work and the same FLOPs in batched matmuls with
    two sets of weights, so this ratio bounds theirs from above."""
    for n_envs in (8, 16):  # the cpu preset's envs, and the paper's
        trainers = {
            n: make_controller_trainer(dataclasses.replace(a2c, n_envs=n), vae, mdn)
            for n in (n_envs, 2 * n_envs)
        }

        def rate(n: int, frames: int, trainers=trainers) -> float:
            return _timed_loop(trainers[n], vae_params, mdn_params, frames)[0]

        for n in trainers:
            rate(n, WARMUP_FRAMES * 2)  # compile
        rates = {n: max(rate(n, SHORT_FRAMES) for _ in range(2)) for n in trainers}
        report(f"envs{2 * n_envs}_frames_per_s", rates[2 * n_envs], "frames/s")
        report(f"side_by_side_bound_E{n_envs}", rates[2 * n_envs] / rates[n_envs], "x")


def _timed_loop(trainer, vae_params, mdn_params, frames: int) -> tuple[float, float]:
    """(frames/s, CPU seconds per frame) of C's whole loop for `frames` from a fresh state."""
    cpu = _process_cpu_s()
    start = time.perf_counter()
    train_controller(
        trainer,
        trainer.init(jax.random.key(SEED)),
        GAME,
        vae_params,
        mdn_params,
        seed=SEED,
        frames=frames,
        progress=False,
    )
    return frames / (time.perf_counter() - start), (_process_cpu_s() - cpu) / frames


def _process_cpu_s() -> float:
    """CPU seconds of this process so far, every thread (ALE's C++ threads and XLA's) included."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime
