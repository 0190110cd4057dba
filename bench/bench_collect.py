"""Section `collect`: frames/s of the project's collector (64x64 RGB, every SPEC §1 setting,
written to disk with hashes) against a plain gymnasium loop over one env that resizes each frame,
both on riverraid with the random data policy, in the same run."""

from __future__ import annotations

import statistics
import tempfile
import time

import numpy as np
from PIL import Image

from wmjax.data import collect
from wmjax.envs import make_gym_env, random_policy_actions

GAME = "riverraid"
ROLLOUTS = 24
MAX_LEN = 400
REPEATS = 3


def _collector_fps(seed: int) -> float:
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        path = collect(
            GAME,
            ROLLOUTS,
            out,
            seed=seed,
            min_len=1,
            max_len=MAX_LEN,
            rollouts_per_shard=ROLLOUTS,
            n_envs=8,
            progress=False,
        )
        elapsed = time.perf_counter() - start
        frames = sum(np.load(p, mmap_mode="r").shape[0] for p in path.glob("shard_*/actions.npy"))
    return frames / elapsed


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
    report("collector_frames_per_s", collector, "frames/s")
    report("gym_loop_frames_per_s", baseline, "frames/s")
    report("speedup_vs_gym_loop", collector / baseline, "x")
