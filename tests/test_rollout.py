"""Rollouts: icil's vectorized Acrobot and the stepping of non-vectorized tasks equal gymnasium's."""

import gymnasium as gym
import numpy as np
import pytest

from icil.envs.acrobot import AcrobotVectorEnv
from icil.envs.rollout import EpisodeGroup, run_episode_groups, run_episodes
from icil.experts import load_expert


def test_vectorized_acrobot_follows_gymnasium_step_for_step():
    n_envs = 16
    reference = gym.make_vec("Acrobot-v1", num_envs=n_envs, vectorization_mode="sync")
    vectorized = AcrobotVectorEnv(n_envs)
    reference_obs, _ = reference.reset(seed=123)
    obs, _ = vectorized.reset(seed=123)
    np.testing.assert_array_equal(obs, reference_obs)
    rng = np.random.default_rng(0)
    finished = 0
    # 1200 steps cross the 500-step limit twice, so truncation and next-step autoreset are covered.
    for _ in range(1200):
        actions = rng.integers(0, 3, n_envs)
        reference_step = reference.step(actions)
        step = vectorized.step(actions)
        # NumPy's vectorized cos/sin may differ from the scalar ones in the last bit
        np.testing.assert_allclose(step[0], reference_step[0], atol=1e-6)
        for value, reference_value in zip(step[1:4], reference_step[1:4], strict=True):
            np.testing.assert_array_equal(value, reference_value)
        finished += int((step[2] | step[3]).sum())
    assert finished >= 2 * n_envs
    reference.close()


def test_vectorized_acrobot_rejects_invalid_actions():
    env = AcrobotVectorEnv(2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="actions"):
        env.step(np.array([0, 3]))


@pytest.mark.parametrize(("task", "gym_id"), [("acrobot", "Acrobot-v1"), ("lunarlander", "LunarLander-v3")])
def test_episodes_equal_gymnasium_sync_vector_env(task, gym_id):
    expert = load_expert(task)
    episodes = 6
    result = run_episodes(gym_id, expert.act, episodes, seed=7)
    env = gym.make_vec(gym_id, num_envs=episodes, vectorization_mode="sync")
    states, _ = env.reset(seed=7)
    returns = np.zeros(episodes)
    lengths = np.zeros(episodes, dtype=np.int64)
    running = np.ones(episodes, dtype=bool)
    while running.any():
        states, rewards, terminated, truncated, _ = env.step(expert.act(states))
        returns += np.where(running, rewards, 0.0)
        lengths += running
        running &= ~(terminated | truncated)
    env.close()
    np.testing.assert_array_equal(result.lengths, lengths)
    np.testing.assert_allclose(result.returns, returns)


def test_groups_in_lockstep_equal_each_group_run_alone():
    expert = load_expert("acrobot")
    shifts = [0.0, 0.3, -0.3]

    def shifted(shift):
        return lambda states: states + shift

    def act(obs):  # (groups, n, d): the expert on shifted observations
        return np.stack([expert.act(o) for o in obs])

    groups = [EpisodeGroup(seed=100 * g, observe=shifted(s)) for g, s in enumerate(shifts)]
    together = run_episode_groups("Acrobot-v1", act, 7, groups, reference_act=expert.act, max_parallel=4)
    for group, result in zip(groups, together, strict=True):
        alone = run_episodes(
            "Acrobot-v1", expert.act, 7, group.seed, group.observe, expert.act, max_parallel=4
        )
        np.testing.assert_array_equal(result.returns, alone.returns)
        np.testing.assert_array_equal(result.lengths, alone.lengths)
        np.testing.assert_array_equal(result.action_match, alone.action_match)
    # the shifted observations make the groups' episodes differ
    assert len({tuple(r.returns) for r in together}) > 1
