"""Both cores: numbers that do not depend on how the work is spread over devices and processes."""

import json
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from icil.envs.pool import EnvBank, IntDiscrete
from icil.envs.rollout import EpisodeGroup, run_episode_groups
from icil.experts import load_expert

FIT_SCRIPT = """
import json, sys
import jax, numpy as np
from icil.runtime.backend import use_all_cores
use_all_cores()
from icil.methods import build_method
from icil.engine.training import fit
from icil.methods.method import DataSpec
from icil.suites.control import get_suite

runs = int(sys.argv[1])
data = [get_suite("cartpole").demonstrations(1, seed=r) for r in range(runs)]
method = build_method("bc", DataSpec.of(data[0]), {"steps": 60})
result = fit(method, data, list(range(runs)), chunk_steps=20)
leaves = jax.tree.leaves(method.policy_params(result.state))
print(json.dumps({"devices": jax.device_count(), "params": [np.asarray(x).tolist() for x in leaves],
                  "history": result.history}))
"""


def fit_in_process(runs: int, cores: int) -> dict:
    environment = {**os.environ, "ICIL_CORES": str(cores)}
    output = subprocess.run(
        [sys.executable, "-c", FIT_SCRIPT, str(runs)],
        env=environment,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return json.loads(output.splitlines()[-1])


@pytest.mark.slow  # three training processes: about 25 s
def test_training_numbers_do_not_depend_on_the_device_count_or_the_run_count():
    one_device = fit_in_process(runs=7, cores=1)
    two_devices = fit_in_process(runs=7, cores=2)
    five_runs = fit_in_process(runs=5, cores=2)
    assert (one_device["devices"], two_devices["devices"]) == (1, 2)
    assert one_device["params"] == two_devices["params"]
    assert one_device["history"] == two_devices["history"]
    # runs 0-4 are the first group whether the cell has 5 runs or 7
    for seven, five in zip(two_devices["params"], five_runs["params"], strict=True):
        assert np.array_equal(np.asarray(seven)[:5], np.asarray(five))
    assert not np.array_equal(
        np.asarray(two_devices["params"][0])[0], np.asarray(two_devices["params"][0])[1]
    )


def test_box2d_episodes_in_worker_processes_are_the_episodes_run_here(monkeypatch):
    expert = load_expert("lunarlander")
    groups = [EpisodeGroup(seed) for seed in (3, 500)]

    def act(obs):  # the expert, a little off, so episodes end at different steps
        actions = np.stack([expert.act(o) for o in obs])
        return np.where(obs[..., 0] > 0.2, 0, actions)

    results = {}
    for cores in (1, 2):
        monkeypatch.setenv("ICIL_CORES", str(cores))
        results[cores] = run_episode_groups("LunarLander-v3", act, 9, groups, reference_act=expert.act)
    for here, workers in zip(results[1], results[2], strict=True):
        assert np.array_equal(here.returns, workers.returns)
        assert np.array_equal(here.lengths, workers.lengths)
        assert np.array_equal(here.action_match, workers.action_match)
    assert len(set(results[2][0].lengths.tolist())) > 1


def _wrapped_episode(gym_id, seed, act):
    """One episode of ``gym.make(gym_id)``, wrappers and all: its states, rewards and end flags."""
    env = gym.make(gym_id)
    state, _ = env.reset(seed=seed)
    states, rewards, ends = [state], [], []
    while True:
        state, reward, terminated, truncated, _ = env.step(int(act(state[None])[0]))
        states.append(state)
        rewards.append(reward)
        ends.append((terminated, truncated))
        if terminated or truncated:
            return np.array(states), np.array(rewards), ends


@pytest.mark.parametrize(("gym_id", "task"), [("LunarLander-v3", "lunarlander"), ("CartPole-v1", "cartpole")])
def test_the_bank_without_wrappers_steps_the_episodes_of_gym_make(gym_id, task):
    expert = load_expert(task)
    seeds = [11, 12, 13]
    bank = EnvBank(gym_id, len(seeds), workers=1)
    assert (
        not isinstance(bank.local.envs[0], gym.Wrapper)
        and bank.local.limit == gym.spec(gym_id).max_episode_steps
    )
    states = [bank.reset(seeds).copy()]  # the bank steps its state array in place
    running = np.ones(len(seeds), dtype=bool)
    rewards, ends, last_ends = [], [], []
    while running.any() and len(states) <= 2 * bank.local.limit:  # no step limit: stop anyway
        step = bank.step(expert.act(states[-1]), running)
        states.append(step[0].copy())
        rewards.append(np.where(running, step[1], np.nan))
        ends.append((step[2] & running, step[3] & running))
        running = running & ~step[2] & ~step[3]
    for i, seed in enumerate(seeds):
        want_states, want_rewards, want_ends = _wrapped_episode(gym_id, seed, expert.act)
        n = len(want_rewards)
        assert np.array_equal(np.stack([s[i] for s in states[: n + 1]]), want_states)
        assert np.array_equal(np.array([r[i] for r in rewards[:n]]), want_rewards)
        assert [(bool(t[i]), bool(u[i])) for t, u in ends[:n]] == want_ends
        last_ends.append(want_ends[-1])
    if task == "cartpole":  # the expert balances to the step limit, which the bank counts itself
        assert last_ends == [(False, True)] * len(seeds)


def test_int_discrete_answers_as_gymnasiums_discrete():
    ours, theirs = IntDiscrete(4, start=1), gym.spaces.Discrete(4, start=1)
    for value in [0, 1, 4, 5, -1, np.int64(2), np.int64(9), 2.0, "2", True, np.array(3)]:
        assert ours.contains(value) == theirs.contains(value), value
    bank = EnvBank("LunarLander-v3", 1, workers=1)
    assert type(bank.local.envs[0].action_space) is IntDiscrete and bank.local.envs[0].action_space.n == 4
