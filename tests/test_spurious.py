import gymnasium as gym
import numpy as np

from icil.envs.spurious import SpuriousObservation
from icil.suites.control import get_suite


def test_training_environments_exact_spurious_block():
    suite = get_suite("cartpole")
    states = np.random.default_rng(0).normal(size=(100, 4))
    for env, multiplier, id_value in zip(suite.train_envs(), (1.0, 2.0), (0.0, 1.0), strict=True):
        x = env.observe(states, np.random.default_rng(1))
        assert x.shape == (100, 4 + 3 + 1)
        np.testing.assert_array_equal(x[:, 4:7], (multiplier * states[:, 1:4]).astype(np.float32))
        assert (x[:, -1] == id_value).all()
        np.testing.assert_array_equal(x[:, 0], states[:, 0].astype(np.float32))  # no noise on dim 0
        noise = x[:, 1:4] - states[:, 1:4]
        assert 0 < np.abs(noise).max() < 0.01


def test_k_cycles_over_last_three_and_id_optional():
    suite = get_suite("acrobot", n_spurious=7, include_id=False)
    env = suite.test_env(seed=3)
    states = np.random.default_rng(0).normal(size=(10, 6))
    x = env.observe(states, np.random.default_rng(0))
    assert x.shape == (10, 6 + 7) == (10, suite.obs_dim)
    expected = states[:, [3, 4, 5, 3, 4, 5, 3]] * env.factors
    np.testing.assert_allclose(x[:, 6:], expected, rtol=1e-6)


def test_test_draw_reproducible_from_seed():
    suite = get_suite("cartpole")
    a, b, c = suite.test_env(5), suite.test_env(5), suite.test_env(6)
    np.testing.assert_array_equal(a.factors, b.factors)
    assert not np.array_equal(a.factors, c.factors)
    assert (np.abs(a.factors) <= 1).all() and a.id_value == 2.0


def test_official_protocol_eigenvector_factors():
    suite = get_suite("cartpole", protocol="official")
    env = suite.test_env(0)
    assert suite.stride == 5 and env.id_value == 3.0 and env.factors.shape == (3, 3)
    np.testing.assert_allclose(env.factors.T @ env.factors, np.eye(3), atol=1e-10)
    states = np.random.default_rng(0).normal(size=(4, 4))
    x = env.observe(states, np.random.default_rng(0))
    np.testing.assert_allclose(x[:, 4:7], states[:, 1:4] @ env.factors, rtol=1e-5, atol=1e-6)


def test_gym_wrapper_exposes_raw_state():
    suite = get_suite("cartpole")
    env = SpuriousObservation(gym.make("CartPole-v1"), suite.train_envs()[1], seed=0)
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs[4:7], 2 * info["raw_state"][1:4], rtol=1e-6)
    obs, *_, info = env.step(0)
    assert obs.shape == (8,) and obs[-1] == 1.0


def test_reference_returns_match_their_measurement():
    import json
    from pathlib import Path

    from icil.suites.control import TASKS

    measured = json.loads((Path(__file__).parents[1] / "benchmarks" / "reference_returns.json").read_text())
    for task, info in TASKS.items():
        assert info.random_return == measured[task]["random_mean"]
        assert info.expert_return == measured[task]["expert_mean"]
        assert measured[task]["episodes"] == 1000
