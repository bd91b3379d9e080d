"""The suites as registered gymnasium environments, and ``evaluate_act`` for any action function."""

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from gymnasium.utils.env_checker import check_env

from icil.engine.training import fit
from icil.errors import IcilError
from icil.evaluation.control import evaluate_act, evaluate_policy
from icil.methods import build_method
from icil.methods.method import DataSpec
from icil.policy.trained import from_fit
from icil.suites.control import TASKS, get_suite
from icil.suites.registration import _TASK_IDS, ENV_IDS

# check_env's notes that do not apply: the wrapper *is* the environment (its unwrapped one is the
# raw task), and the spaces are unbounded like the raw tasks' own (CartPole's too).
EXPECTED_CHECKER_NOTES = ("is different from the unwrapped version", "space m[a-z]+imum value is -?infinity")


def test_every_suite_is_registered():
    assert set(ENV_IDS) == set(TASKS) and {name: t.gym_id for name, t in TASKS.items()} == _TASK_IDS
    for suite, env_id in ENV_IDS.items():
        spec = gym.spec(env_id)
        assert spec.kwargs == {"suite": suite}
        assert spec.max_episode_steps == gym.spec(TASKS[suite].gym_id).max_episode_steps


@pytest.mark.parametrize("suite", sorted(ENV_IDS))
@pytest.mark.parametrize("env_name", ["train1", "test"])
def test_check_env_passes(suite, env_name):
    env = gym.make(ENV_IDS[suite], env=env_name, run_seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any other note of check_env fails the test
        for note in EXPECTED_CHECKER_NOTES:
            warnings.filterwarnings("ignore", message=f".*{note}")
        check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("suite", sorted(ENV_IDS))
def test_seeded_reset_repeats_episode_and_noise(suite):
    env = gym.make(ENV_IDS[suite], env="test", run_seed=1)

    def episode(seed):
        obs, _ = env.reset(seed=seed)
        observations = [obs]
        for action in np.random.default_rng(0).integers(0, TASKS[suite].n_actions, 20):
            obs, *_ = env.step(int(action))
            observations.append(obs)
        return np.stack(observations)

    first, again, other = episode(7), episode(7), episode(8)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    env.close()


@pytest.mark.parametrize("env_name", ["train0", "train1", "test"])
def test_observation_is_the_suite_environment_layout(env_name):
    suite = get_suite("cartpole")
    features = suite.env(env_name, 3)
    env = gym.make(ENV_IDS["cartpole"], env=env_name, run_seed=3)
    obs, info = env.reset(seed=5)
    raw = info["raw_state"]
    assert obs.shape == (suite.obs_dim,) == env.observation_space.shape and obs.dtype == np.float32
    # the documented noise seed: SeedSequence([run_seed, reset seed])
    rng = np.random.default_rng(np.random.SeedSequence([3, 5]))
    np.testing.assert_array_equal(obs, features.observe(raw[None], rng)[0])
    np.testing.assert_allclose(obs[4:7], features.spurious(raw[None])[0], rtol=1e-6)
    assert obs[-1] == features.id_value and obs[0] == np.float32(raw[0])
    assert 0 < np.abs(obs[1:4] - raw[1:4]).max() < 0.01  # the noise is there, and small
    obs, *_, info = env.step(1)
    np.testing.assert_array_equal(obs, features.observe(info["raw_state"][None], rng)[0])
    env.close()


def test_suite_options_shape_the_observation():
    env = gym.make(ENV_IDS["acrobot"], env="test", run_seed=2, n_spurious=5, include_id=False)
    features = get_suite("acrobot", n_spurious=5, include_id=False).test_env(2)
    obs, info = env.reset(seed=0)
    assert obs.shape == (6 + 5,)
    np.testing.assert_allclose(obs[6:], features.spurious(info["raw_state"][None])[0], rtol=1e-5)
    official = gym.make(ENV_IDS["cartpole"], env="test", run_seed=2, protocol="official")
    assert official.reset(seed=0)[0][-1] == 3.0  # the official protocol's test id


def test_bad_arguments_name_the_choices():
    with pytest.raises(IcilError, match=r"no environment 'validation'.*train0, train1 or test"):
        gym.make(ENV_IDS["cartpole"], env="validation")
    with pytest.raises(IcilError, match="run_seed must be a non-negative integer"):
        gym.make(ENV_IDS["cartpole"], run_seed=-1)
    with pytest.raises(IcilError, match="official protocol is defined for CartPole"):
        gym.make(ENV_IDS["acrobot"], protocol="official")
    with pytest.raises(IcilError, match="unknown option seed; the environments take env, run_seed"):
        gym.make(ENV_IDS["cartpole"], seed=3)


def test_import_icil_registers_the_environments():
    script = "import icil, gymnasium\nprint(gymnasium.make('icil/LunarLander-spurious-v0').observation_space.shape)\n"
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "(12,)"
    # registering imports no Box2D, so clinical users without it can still import icil
    lazy = "import sys, icil, gymnasium; gymnasium.spec('icil/Acrobot-spurious-v0'); print('Box2D' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", lazy], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.strip() == "False", result.stderr


@pytest.fixture(scope="module")
def one_run_policy(cartpole_data):
    bc = build_method("bc", DataSpec.of(cartpole_data), {"steps": 50})
    return from_fit(bc, fit(bc, [cartpole_data], [4]).state, (4,), {})


def test_evaluate_act_equals_evaluate_policy(one_run_policy, cartpole_suite):
    envs = ("train0", "test")
    expected = evaluate_policy(one_run_policy, cartpole_suite, envs=envs, episodes=4)
    rows = evaluate_act(lambda obs: one_run_policy.act(obs)[0], "cartpole", envs=envs, episodes=4, seed=4)
    pd.testing.assert_frame_equal(rows, expected)
    other_seed = evaluate_act(lambda obs: one_run_policy.act(obs)[0], cartpole_suite, envs=envs, episodes=4)
    assert other_seed["seed"].tolist() == [0, 0]
    assert other_seed["factors"][1] != expected["factors"][1]  # seed 0 meets its own test environment


def test_evaluate_act_refuses_bad_actions(cartpole_suite):
    with pytest.raises(IcilError, match=r"returned shape \(3, 1\) for 3 observations"):
        evaluate_act(lambda obs: np.zeros((len(obs), 1), int), cartpole_suite, episodes=3)
    with pytest.raises(IcilError, match="returned action 2; suite cartpole has actions 0 to 1"):
        evaluate_act(lambda obs: np.full(len(obs), 2), cartpole_suite, episodes=3)
    with pytest.raises(IcilError, match="unknown suite 'pong'"):
        evaluate_act(lambda obs: np.zeros(len(obs), int), "pong", episodes=3)
    with pytest.raises(IcilError, match="episodes must be at least 1"):
        evaluate_act(lambda obs: np.zeros(len(obs), int), cartpole_suite, episodes=0)
    with pytest.raises(IcilError, match="seed must be a non-negative integer, got -1"):
        evaluate_act(lambda obs: np.zeros(len(obs), int), cartpole_suite, episodes=1, seed=-1)


@pytest.mark.experts
def test_stable_baselines3_model_through_evaluate_act():
    sb3 = pytest.importorskip("stable_baselines3")
    env = gym.make(ENV_IDS["cartpole"], env="train0")
    model = sb3.PPO("MlpPolicy", env, seed=0, device="cpu")  # untrained: only the plumbing is tested
    act = lambda obs: model.predict(obs, deterministic=True)[0]  # noqa: E731
    rows = evaluate_act(act, "cartpole", envs=("train0", "test"), episodes=3, seed=1)
    assert rows["env"].tolist() == ["train0", "test"] and (rows["episodes"] == 3).all()
    assert ((rows["return"] >= 8) & (rows["return"] <= 500)).all()
    np.testing.assert_allclose(rows["normalized_return"], get_suite("cartpole").normalize(rows["return"]))
    pd.testing.assert_frame_equal(
        rows, evaluate_act(act, "cartpole", envs=("train0", "test"), episodes=3, seed=1)
    )
