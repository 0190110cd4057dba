"""Section `collect`: frames/s of the project's collector (64x64 RGB, every design §1 setting,
written to disk with hashes) against a plain gymnasium loop over one env that resizes each frame,
both on riverraid with the random data policy, in the same run.

The collector runs one game's collection of the `cpu` preset (its rollout count, lengths, shard
size and env count), so fixed costs (building and resetting the emulators, the last shard's
write, which nothing can overlap) weigh as they do in a real run. The raw stepping rate of the
ale-py vector env alone (`vector_env_frames_per_s`) is printed as the ceiling of any collector."""

from __future__ import annotations

import statistics
import tempfile
import time

import numpy as np
from PIL import Image

from wmjax.config.presets import preset
from wmjax.data import collect
from wmjax.data.envs import VectorAtari, make_gym_env, random_policy_actions

GAME = "riverraid"
DATA = preset("cpu").data
REPEATS = 3


def _collector_fps(seed: int) -> float:
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        path = collect(
            GAME,
            DATA.rollouts_per_game,
            out,
            seed=seed,
            min_len=DATA.min_len,
            max_len=DATA.max_len,
            rollouts_per_shard=DATA.rollouts_per_shard,
            n_envs=DATA.n_envs,
            progress=False,
        )
        elapsed = time.perf_counter() - start
        frames = sum(np.load(p, mmap_mode="r").shape[0] for p in path.glob("shard_*/actions.npy"))
    return frames / elapsed


def _vector_env_fps(n_steps: int, seed: int) -> float:
    """Frames/s of the vector env stepping alone (random actions, no recording, no disk)."""
    with VectorAtari(GAME, DATA.n_envs, max_steps=DATA.max_len) as env:
        env.reset(np.arange(DATA.n_envs) + seed)
        rng = np.random.default_rng(seed)
        start = time.perf_counter()
        for _ in range(n_steps):
            env.step(rng.integers(0, 6, DATA.n_envs))
        elapsed = time.perf_counter() - start
    return n_steps * DATA.n_envs / elapsed


def _gym_loop_fps(n_frames: int, seed: int) -> float:
    env = make_gym_env(GAME)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    previous = np.full(1, -1, np.int32)
    frames = []
    start = time.perf_counter()
    for _ in range(n_frames):
        frames.append(np.asarray(Image.fromarray(obs).resize((64, 64), Image.BILINEAR)))
        action = random_policy_actions(rng, previous, 0.5)
        obs, _, terminated, truncated, _ = env.step(int(action[0]))
        previous = action
        if terminated or truncated:
            obs, _ = env.reset()
            previous[:] = -1
    elapsed = time.perf_counter() - start
    env.close()
    return n_frames / elapsed


def run(report) -> None:
    _collector_fps(seed=100)  # warm-up: ROM load, page cache
    collector = statistics.median(_collector_fps(seed=s) for s in range(REPEATS))
    _gym_loop_fps(500, seed=100)
    baseline = statistics.median(_gym_loop_fps(4000, seed=s) for s in range(REPEATS))
    vector_env = statistics.median(_vector_env_fps(1200, seed=s) for s in range(REPEATS))
    report("collector_frames_per_s", collector, "frames/s")
    report("gym_loop_frames_per_s", baseline, "frames/s")
    report("vector_env_frames_per_s", vector_env, "frames/s")
    report("speedup_vs_gym_loop", collector / baseline, "x")
    report("vector_env_vs_gym_loop", vector_env / baseline, "x")
