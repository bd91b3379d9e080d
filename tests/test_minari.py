"""Rewards and truncations in collected datasets, and datasets to and from Minari (the real package).

Everything runs on two real CartPole expert trajectories per training environment (``cartpole_data``)
and writes Minari datasets only under a temporary root.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from icil.data.store import load_dataset, save_dataset
from icil.data.transitions import Transitions
from icil.errors import IcilError
from icil.minari_io.from_minari import import_minari
from icil.minari_io.to_minari import export_minari
from icil.suites.control import get_suite
from in_process import run_icil

minari = pytest.importorskip("minari")
from minari.data_collector import EpisodeBuffer  # noqa: E402  (after the skip: needs minari)

FIELDS = ("obs", "actions", "next_obs", "rewards", "terminated", "truncated", "episode_ids", "timesteps")
IDS = ["icil/cartpole-train0/expert-v0", "icil/cartpole-train1/expert-v0"]


def suite_manifest() -> dict:
    suite = get_suite("cartpole")
    return {
        "suite": suite.to_json(),
        "environments": {env.name: env.to_json() for env in suite.train_envs()},
        "expert": {"task": "cartpole", "algo": "ppo", "gym_id": "CartPole-v1"},
    }


@pytest.fixture
def dataset_dir(tmp_path, cartpole_data) -> Path:
    return save_dataset(tmp_path / "ds", cartpole_data, suite_manifest())


@pytest.fixture
def root(tmp_path, monkeypatch) -> Path:
    """A Minari root of the test's own; HOME is moved too, so a write to ~/.minari would show."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    return tmp_path / "minari"


def assert_same(a: Transitions, b: Transitions, fields=FIELDS) -> None:
    for name in fields:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert getattr(a, name).dtype == getattr(b, name).dtype, name


# --------------------------------------------------------------------------- rewards and truncations


def test_collected_cartpole_has_rewards_and_truncations(cartpole_data):
    assert cartpole_data.rewards.dtype == np.float32 and (cartpole_data.rewards == 1.0).all()
    assert not cartpole_data.terminated.any()  # the expert balances the pole for all 500 steps
    for env in range(2):
        for episode in range(2):
            rows = (cartpole_data.env_ids == env) & (cartpole_data.episode_ids == episode)
            truncated = cartpole_data.truncated[rows]
            assert rows.sum() == 500 and truncated[-1] and not truncated[:-1].any()


def test_a_terminated_episode_is_not_truncated():
    data = get_suite("acrobot").demonstrations(n_traj=1, seed=0)  # the expert swings up in ~80 steps
    assert data.terminated.sum() == 2 and not data.truncated.any()  # one episode per environment
    np.testing.assert_array_equal(data.rewards, np.where(data.terminated, 0.0, -1.0))  # 0 at the goal


def test_rewards_are_summed_over_the_stride():
    data = get_suite("acrobot", stride=3).demonstrations(n_traj=1, seed=0)
    np.testing.assert_array_equal(
        data.rewards, np.where(data.terminated, -2.0, -3.0)
    )  # -1, -1, 0 at the goal


def test_rewards_and_truncations_are_saved_and_old_datasets_still_load(tmp_path, cartpole_data):
    loaded = load_dataset(save_dataset(tmp_path / "new", cartpole_data, {}))
    assert loaded.manifest["optional_fields"] == ["rewards", "truncated"]
    assert_same(loaded.transitions, cartpole_data)
    old = Transitions(
        **{k: v for k, v in cartpole_data.arrays().items() if k not in ("rewards", "truncated")},
        env_names=cartpole_data.env_names,
        n_actions=2,
    )
    path = save_dataset(tmp_path / "old", old, {})
    manifest = json.loads((path / "manifest.json").read_text())
    del manifest["optional_fields"]  # as written before icil kept rewards
    (path / "manifest.json").write_text(json.dumps(manifest))
    loaded = load_dataset(path).transitions
    assert loaded.rewards is None and loaded.truncated is None and loaded.optional_fields == ()
    assert_same(loaded, cartpole_data, ("obs", "actions", "next_obs", "terminated"))


def test_bad_rewards_and_truncations_are_named(tmp_path, cartpole_data):
    arrays = cartpole_data.arrays()
    common = dict(env_names=cartpole_data.env_names, n_actions=2)
    rewards = arrays["rewards"].copy()
    rewards[3] = np.nan
    with pytest.raises(IcilError, match=r"field 'rewards' has non-finite values in rows 3"):
        Transitions(**{**arrays, "rewards": rewards}, **common)
    with pytest.raises(IcilError, match=r"field 'rewards' has 5 rows, 'obs' has 2000"):
        Transitions(**{**arrays, "rewards": rewards[:5]}, **common)
    with pytest.raises(IcilError, match=r"field 'truncated' must be boolean"):
        Transitions(**{**arrays, "truncated": arrays["truncated"].astype(int)}, **common)
    without = Transitions(**{k: v for k, v in arrays.items() if k != "rewards"}, **common)
    with pytest.raises(IcilError, match=r"cannot pool .*optional fields \['truncated'\]"):
        Transitions.concatenate([cartpole_data, without])
    path = save_dataset(tmp_path / "ds", cartpole_data, {})
    manifest = json.loads((path / "manifest.json").read_text())
    (path / "manifest.json").write_text(json.dumps({**manifest, "optional_fields": ["reward"]}))
    with pytest.raises(IcilError, match=r"manifest.json: field 'optional_fields' must list some of"):
        load_dataset(path)
    (path / "manifest.json").write_text(json.dumps(manifest))
    with np.load(path / "train1.npz") as archive:
        content = {k: archive[k] for k in archive.files if k != "truncated"}
    np.savez_compressed(path / "train1.npz", **content)
    with pytest.raises(IcilError, match=r"train1.npz: field 'truncated' is missing"):
        load_dataset(path)


# --------------------------------------------------------------------------- Minari


def test_export_and_import_round_trip(dataset_dir, root, cartpole_data, tmp_path):
    assert export_minari(dataset_dir, "icil/cartpole", root) == IDS
    assert "MINARI_DATASETS_PATH" not in os.environ  # restored
    assert not (tmp_path / "home").exists()  # nothing under ~/.minari
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        exported = minari.load_dataset(IDS[1])
        assert exported.observation_space == gym.spaces.Box(-np.inf, np.inf, (8,), np.float32)
        assert exported.action_space == gym.spaces.Discrete(2)
        assert exported.total_episodes == 2 and exported.total_steps == 1000
        icil = exported.storage.metadata["icil"]
        assert icil["gym_id"] == "CartPole-v1" and icil["env_name"] == "train1"
        assert icil["environment"]["factors"] == [2.0, 2.0, 2.0] and icil["suite"]["name"] == "cartpole"
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    imported = import_minari(IDS, root)
    assert imported.transitions.env_names == ("train0", "train1")
    assert_same(imported.transitions, cartpole_data, (*FIELDS, "env_ids"))
    assert imported.manifest["suite"] == get_suite("cartpole").to_json()
    assert imported.manifest["minari"]["ids"] == dict(zip(("train0", "train1"), IDS, strict=True))


def test_cli_round_trip(dataset_dir, root, cartpole_data, tmp_path, capsys, monkeypatch):
    icil = functools.partial(run_icil, capsys)

    # relative paths, as typed at a prompt: minari itself would join a relative root twice
    monkeypatch.chdir(tmp_path)
    done = icil("export", "ds", "icil/cp", "--to", "minari", "--minari-root", root.name)
    assert done.returncode == 0 and "icil/cp-train1/expert-v0" in done.stdout, done.stderr
    again = icil("export", "ds", "icil/cp", "--to", "minari", "--minari-root", root.name)
    assert again.returncode == 2 and "already exist" in again.stderr
    ids = "icil/cp-train0/expert-v0,icil/cp-train1/expert-v0"
    done = icil("collect", "--from-minari", ids, "--out", "back", "--minari-root", root.name)
    assert done.returncode == 0, done.stderr
    back = load_dataset(tmp_path / "back")
    assert_same(back.transitions, cartpole_data, (*FIELDS, "env_ids"))
    assert back.manifest["suite"]["name"] == "cartpole" and back.manifest["source"] == "minari"
    assert not (tmp_path / "home").exists()


def tiny_minari(dataset_id: str, root: Path, action_space: gym.Space, obs_dim: int = 3) -> None:
    """A one-episode Minari dataset of 4 steps, written with Minari's own API."""
    rng = np.random.default_rng(0)
    episode = EpisodeBuffer(
        observations=rng.normal(size=(5, obs_dim)).astype(np.float32),
        actions=np.stack([action_space.sample() for _ in range(4)]),
        rewards=np.ones(4),
        terminations=np.array([False, False, False, True]),
        truncations=np.zeros(4, bool),
    )
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        minari.create_dataset_from_buffers(
            dataset_id,
            [episode],
            observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
            action_space=action_space,
        )
    finally:
        del os.environ["MINARI_DATASETS_PATH"]


@pytest.mark.filterwarnings("ignore::UserWarning")  # minari's reminders of the metadata a test leaves out
def test_import_refuses_what_does_not_fit(root):
    tiny_minari("test/box-v0", root, gym.spaces.Box(-1.0, 1.0, (2,), np.float32))
    with pytest.raises(IcilError, match=r"Minari dataset test/box-v0: action space Box.* discrete"):
        import_minari(["test/box-v0"], root)
    tiny_minari("test/three-v0", root, gym.spaces.Discrete(2))
    tiny_minari("test/four-v0", root, gym.spaces.Discrete(2), obs_dim=4)
    with pytest.raises(IcilError, match=r"test/four-v0: 4 observation dimensions .* test/three-v0 has 3"):
        import_minari(["test/three-v0", "test/four-v0"], root)
    with pytest.raises(IcilError, match=r"Minari dataset test/missing-v0 not found under .*minari"):
        import_minari(["test/three-v0", "test/missing-v0"], root)
    with pytest.raises(IcilError, match=r"'\.\./x-v0' is malformed"):
        import_minari(["../x-v0"], root)
    one = import_minari(["test/three-v0"], root).transitions
    assert one.env_names == ("test_three-v0",) and len(one) == 4 and one.terminated[-1]
    assert "suite" not in import_minari(["test/three-v0"], root).manifest


def test_missing_id_under_a_missing_root_creates_nothing(tmp_path):
    with pytest.raises(IcilError, match=r"icil/none-v0 not found under"):
        import_minari(["icil/none-v0"], tmp_path / "nowhere")
    assert not (tmp_path / "nowhere").exists()


def test_export_refuses_what_minari_cannot_hold(tmp_path, root, cartpole_data):
    every_other = cartpole_data.select(cartpole_data.timesteps % 2 == 0)
    path = save_dataset(tmp_path / "gaps", every_other, {})
    with pytest.raises(IcilError, match=r"gaps: environment 'train0', episode 0: timesteps are not 0, 1"):
        export_minari(path, "icil/gaps", root)
    no_rewards = Transitions(
        **{k: v for k, v in cartpole_data.arrays().items() if k != "rewards"},
        env_names=cartpole_data.env_names,
        n_actions=2,
    )
    path = save_dataset(tmp_path / "old", no_rewards, {})
    with pytest.raises(IcilError, match=r"old: the dataset has no rewards"):
        export_minari(path, "icil/old", root)
    arrays = {**cartpole_data.arrays(), "next_obs": cartpole_data.obs}  # not the following observation
    path = save_dataset(tmp_path / "stride", Transitions(**arrays, env_names=("a", "b"), n_actions=2), {})
    with pytest.raises(IcilError, match=r"stride: environment 'a', episode 0: next_obs is not the next"):
        export_minari(path, "icil/stride", root)
    with pytest.raises(IcilError, match=r"Minari name 'bad name' .* does not accept"):
        export_minari(load_dataset(tmp_path / "gaps"), "bad name", root)
    assert not root.exists()  # every refusal came before a write


def test_a_missing_minari_package_names_the_extra(monkeypatch, dataset_dir, root):
    monkeypatch.setitem(sys.modules, "minari", None)  # what `import minari` meets when it is not installed
    with pytest.raises(IcilError, match=r"install the 'minari' extra"):
        export_minari(dataset_dir, "icil/cartpole", root)
    with pytest.raises(IcilError, match=r"install the 'minari' extra"):
        import_minari(IDS, root)
