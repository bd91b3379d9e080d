"""End to end on real data: the shipped CartPole expert, 2 trajectories per training environment."""

import numpy as np

from icil.engine.training import fit
from icil.evaluation.control import action_match_table, evaluate_policy
from icil.methods import build_method
from icil.methods.method import DataSpec
from icil.policy.trained import Policy, from_fit
from in_process import run_icil, run_icil_process


def test_collection_is_reproducible_and_well_formed(cartpole_suite, cartpole_data):
    again = cartpole_suite.demonstrations(n_traj=2, seed=0)
    for name, value in cartpole_data.arrays().items():
        np.testing.assert_array_equal(getattr(again, name), value)
    other = cartpole_suite.demonstrations(n_traj=2, seed=1)
    assert not np.array_equal(other.obs[:10], cartpole_data.obs[:10])
    assert cartpole_data.env_counts().tolist() == [1000, 1000]  # the expert balances 500 steps
    # next_obs is the observation one step later within each episode
    same_episode = (cartpole_data.episode_ids[1:] == cartpole_data.episode_ids[:-1]) & (
        cartpole_data.env_ids[1:] == cartpole_data.env_ids[:-1]
    )
    np.testing.assert_array_equal(
        cartpole_data.next_obs[:-1][same_episode], cartpole_data.obs[1:][same_episode]
    )


def test_nested_datasets(cartpole_suite, cartpole_data):
    one = cartpole_suite.demonstrations(n_traj=1, seed=0)
    first = cartpole_data.select(cartpole_data.episode_ids == 0)
    np.testing.assert_array_equal(one.actions, first.actions)


def test_official_stride_buffer(cartpole_data):
    from icil.suites.control import get_suite

    data = get_suite("cartpole", protocol="official").demonstrations(n_traj=1, seed=0)
    assert data.env_counts().tolist() == [99, 99]  # range(500 - 5 - 1) every 5th step
    assert not data.terminated.any()


def test_bc_trains_saves_and_evaluates(tmp_path, cartpole_suite, cartpole_data):
    bc = build_method("bc", DataSpec.of(cartpole_data), {"steps": 200})
    result = fit(bc, [cartpole_data], [0, 1])
    assert result.history[-1]["accuracy"][0] > 0.8
    policy = from_fit(bc, result.state, (0, 1), {"suite": cartpole_suite.to_json()})
    policy.save(tmp_path / "policy")
    loaded = Policy.load(tmp_path / "policy")
    rows = evaluate_policy(loaded, cartpole_suite, envs=("train0", "test"), episodes=5)
    assert len(rows) == 4 and set(rows["env"]) == {"train0", "test"}
    assert ((rows["return"] >= 8) & (rows["return"] <= 500)).all()
    assert np.allclose(rows["normalized_return"], cartpole_suite.normalize(rows["return"]))
    again = evaluate_policy(loaded, cartpole_suite, envs=("train0", "test"), episodes=5)
    assert rows.equals(again)
    matching = action_match_table(loaded, cartpole_data)
    assert (matching["acc"] > 0.7).all() and set(matching.columns) >= {"acc", "auc", "apr"}


def test_cli_collect_train_evaluate(tmp_path, capsys):
    """The command in its own process (the entry point a user types), then the rest in this one."""
    data, policy = tmp_path / "data", tmp_path / "policy"
    done = run_icil_process(
        "collect", "--suite", "cartpole", "--n-traj", "1", "--seed", "3", "--out", str(data)
    )
    assert done.returncode == 0, done.stderr
    args = (
        "train",
        "--method",
        "bc",
        "--data",
        str(data),
        "--seeds",
        "2",
        "--steps",
        "100",
        "--out",
        str(policy),
    )
    done = run_icil(capsys, *args)
    assert done.returncode == 0, done.stderr
    done = run_icil(capsys, "evaluate", "--policy", str(policy), "--episodes", "3")
    assert done.returncode == 0, done.stderr
    assert (policy / "evaluation.csv").read_text().count("\n") == 5


def test_cli_errors_are_one_line(tmp_path, capsys):
    done = run_icil_process(
        "train", "--method", "bc", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "p")
    )
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "manifest.json: file not found" in done.stderr
    done = run_icil(capsys, "collect", "--suite", "pong", "--n-traj", "1", "--out", str(tmp_path / "d"))
    assert done.returncode == 2 and "unknown suite 'pong'" in done.stderr
    assert "Traceback" not in done.stderr
