import numpy as np
import pytest

from wmjax.config import ALL_GAMES, ConfigError, EnvConfig
from wmjax.data.envs import (
    ACTION_MEANINGS,
    EnvPool,
    VectorAtari,
    clip_reward,
    game_id,
    make_gym_env,
    random_policy_actions,
)


def test_action_map_is_the_first_six_of_the_full_set():
    env = make_gym_env("tutankham")  # a game whose minimal action set differs from these six
    assert env.action_space.n == 18
    assert tuple(a.name for a in env.unwrapped._action_set[:6]) == ACTION_MEANINGS
    env.close()


def test_snake_case_rom_ids_map_to_their_v5_ids():
    assert game_id("montezuma_revenge") == "ALE/MontezumaRevenge-v5"
    assert game_id("ms_pacman") == "ALE/MsPacman-v5"
    assert game_id("up_n_down") == "ALE/UpNDown-v5"
    assert game_id("asterix") == "ALE/Asterix-v5"
    assert all(game_id(g).startswith("ALE/") and game_id(g).endswith("-v5") for g in ALL_GAMES)
    with pytest.raises(ConfigError, match="did you mean riverraid"):
        game_id("riveraid")


@pytest.mark.parametrize("game", ["asterix", "montezuma_revenge"])
def test_a_game_outside_the_paper_plays_with_the_six_actions(game):
    env = make_gym_env(game)  # checks that its first six full-set actions are ACTION_MEANINGS
    assert env.spec.id == game_id(game) and env.action_space.n == 18
    env.close()
    with VectorAtari(game, 2, max_steps=5) as vector:
        obs = vector.reset(np.array([0, 1]))
        assert obs.shape == (2, 64, 64, 3) and obs.dtype == np.uint8
        vector.step(np.array([0, 5]))


def test_vector_env_observations_rewards_and_game_over():
    rng = np.random.default_rng(0)
    with VectorAtari("riverraid", 2, max_steps=2000) as env:
        obs = env.reset(np.array([0, 1]))
        assert obs.shape == (2, 64, 64, 3) and obs.dtype == np.uint8
        previous = np.full(2, -1, np.int32)
        saw_terminal, rewards, raw = False, [], []
        for _ in range(3000):
            actions = random_policy_actions(rng, previous, 0.5)
            step = env.step(actions)
            assert step.obs.shape == (2, 64, 64, 3) and step.obs.dtype == np.uint8
            rewards.append(step.reward)
            raw.append(step.raw_reward)
            if step.terminated.any():
                # terminal is game over, not a life loss
                assert (step.lives[step.terminated] == 0).all()
                saw_terminal = True
                break
            previous = actions
        assert saw_terminal
        rewards, raw = np.concatenate(rewards), np.concatenate(raw)
        assert set(np.unique(rewards)) <= {-1.0, 0.0, 1.0}
        assert raw.max() > 1  # riverraid scores raw points in tens; the clipped copy is 1
        np.testing.assert_array_equal(rewards, clip_reward(raw))


def test_next_step_autoreset_is_flagged_and_truncation_at_max_steps():
    with VectorAtari("crazy_climber", 1, max_steps=10) as env:
        first = env.reset(np.array([3]))
        steps = [env.step(np.array([0])) for _ in range(12)]
    assert [s.truncated[0] for s in steps[:10]] == [False] * 9 + [True]
    assert not steps[9].terminated[0]
    # the 11th step only resets: flagged, no reward, and it returns the first frame again
    assert steps[10].is_reset_step[0] and steps[10].raw_reward[0] == 0
    np.testing.assert_array_equal(steps[10].obs[0], first[0])
    assert not steps[11].is_reset_step[0]


def test_random_policy_repeat_rate():
    rng = np.random.default_rng(1)
    n_envs, n_steps = 64, 2000
    previous = np.full(n_envs, -1, np.int32)
    history = []
    for _ in range(n_steps):
        previous = random_policy_actions(rng, previous, 0.5)
        history.append(previous)
    history = np.array(history)
    same = (history[1:] == history[:-1]).mean()
    # repeat w.p. 0.5, else uniform over 6 (which may draw the same action): 0.5 + 0.5 / 6
    assert same == pytest.approx(0.5 + 0.5 / 6, abs=0.01)
    counts = np.bincount(history.ravel(), minlength=6) / history.size
    np.testing.assert_allclose(counts, 1 / 6, atol=0.01)
    assert history.min() >= 0 and history.max() <= 5


def test_random_policy_is_seeded():
    a = random_policy_actions(np.random.default_rng(5), np.full(100, -1, np.int32), 0.5)
    b = random_policy_actions(np.random.default_rng(5), np.full(100, -1, np.int32), 0.5)
    np.testing.assert_array_equal(a, b)


def _play(env: VectorAtari, seeds: list[int], actions: np.ndarray) -> list[np.ndarray]:
    results = [env.reset(np.array(seeds))]
    for a in actions:
        step = env.step(a)
        results += [step.obs, step.raw_reward, step.terminated, step.truncated, step.is_reset_step]
    return results


@pytest.mark.parametrize("game", ["riverraid", "tutankham"])
def test_a_pooled_env_reset_with_seeds_steps_as_a_new_one(game):
    """C's exposures reuse the pool's emulators: after a reset with seeds, a used env (left
    mid-episode, sticky actions on) gives the very frames, rewards and episode ends a new one
    gives."""
    actions = np.random.default_rng(0).integers(0, 6, (300, 2))
    pool = EnvPool()
    used = pool.get(game, 2, EnvConfig(), max_steps=40)
    _play(used, [11, 12], actions[:137])  # ends mid-episode
    assert pool.get(game, 2, EnvConfig(), max_steps=40) is used
    assert pool.get(game, 2, EnvConfig(), max_steps=40, slot=1) is not used
    again = _play(used, [5, 6], actions)
    with VectorAtari(game, 2, max_steps=40) as new:
        fresh = _play(new, [5, 6], actions)
    for a, b in zip(again, fresh, strict=True):
        np.testing.assert_array_equal(a, b)
    assert sum(int(np.sum(x)) for x in fresh[4::5]) > 0  # episodes were cut (and reset) on the way
    pool.close()
