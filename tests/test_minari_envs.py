"""Minari datasets that bring their environments (issue 47), tested with Minari's own API.

An export records icil's registered environment as ``env_spec`` and the run's test environment as
``eval_env_spec``; ``minari.load_dataset(id).recover_environment(eval_env=True)`` gives it for every
control suite, and a policy scores there what ``icil evaluate`` scores. Frames, clinical cohorts and
tables have none and say so. Everything is written under a temporary Minari root.
"""

from __future__ import annotations

import functools
import os
import re
import sys
import types
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest

from icil.data.frames import EpisodeFrames, load_frame_dataset, save_frame_dataset
from icil.data.store import load_dataset, save_dataset
from icil.envs.rollout import random_policy
from icil.errors import IcilError
from icil.evaluation.control import evaluate_act, evaluation_seeds
from icil.minari_io.from_minari import import_minari
from icil.minari_io.to_minari import export_minari, export_to_minari
from icil.policy.trained import Policy
from icil.suites.collect import collect_to_dir
from icil.suites.control import get_suite
from icil.suites.pixels import PixelSuite
from icil.suites.registration import ENV_IDS
from in_process import run_icil

minari = pytest.importorskip("minari")

DOCS = Path(__file__).resolve().parents[1] / "docs" / "minari.md"


@pytest.fixture
def root(tmp_path, monkeypatch) -> Path:
    """A Minari root of the test's own, which Minari's own calls read; HOME is moved too."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    path = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


def play(env: gym.Env, act, seeds) -> list[float]:
    """The return of one episode from each reset seed, ``act`` mapping one observation to an action."""
    returns = []
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(int(act(obs)))
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    return returns


# --------------------------------------------------------------------------- control suites

OPTIONS = {
    "cartpole": {"train_factors": [1.0, -1.0], "test_laws": [{"name": "far", "uniform": [2.0, 3.0]}]},
    "acrobot": {"n_spurious": 5, "include_id": False},
    "lunarlander": {"noise_std": 0.01},
}


@pytest.mark.parametrize("name", sorted(ENV_IDS))
def test_every_control_suite_recovers_its_training_and_test_environment(name, tmp_path, root):
    if name == "lunarlander":
        pytest.importorskip("Box2D")
    suite = get_suite(name, **OPTIONS[name])
    data = suite.demonstrations(n_traj=1, seed=0, expert=random_policy(suite.n_actions, 0))
    manifest = {"suite": suite.to_json(), "environments": {e.name: e.to_json() for e in suite.train_envs()}}
    ids = export_minari(save_dataset(tmp_path / "ds", data, manifest), f"icil/{name}", root, run_seed=3)
    for index, dataset_id in enumerate(ids):
        env_name = f"train{index}"
        dataset = minari.load_dataset(dataset_id)
        episodes = list(dataset.iterate_episodes())
        part = data.for_env(index)
        assert len(episodes) == 1 and len(episodes[0].actions) == len(part)
        np.testing.assert_array_equal(episodes[0].observations[:-1], part.obs)
        np.testing.assert_array_equal(episodes[0].rewards, part.rewards)
        expected = {"suite": name, **{k: v for k, v in suite.to_json().items() if k != "name"}}
        assert dataset.env_spec.id == ENV_IDS[name]
        assert dataset.env_spec.kwargs == {**expected, "env": env_name, "run_seed": 3}
        icil = dataset.storage.metadata["icil"]
        assert icil["suite"] == suite.to_json() and icil["run_seed"] == 3 and "no_gymnasium" not in icil
        assert set(icil["gymnasium"]["envs"]) == set(suite.env_names)

        for eval_env, features in ((False, suite.env(env_name, 3)), (True, suite.test_env(3))):
            env = dataset.recover_environment(eval_env=eval_env)
            assert env.spec.kwargs["env"] == ("test" if eval_env else env_name)
            assert env.observation_space == dataset.observation_space
            assert env.spec.max_episode_steps == gym.spec(suite.gym_id).max_episode_steps
            obs, info = env.reset(seed=11)
            for _ in range(5):  # the spurious block is the run's, step after step
                np.testing.assert_allclose(
                    obs[suite.task.raw_dim :][: features.n_spurious],
                    features.spurious(info["raw_state"][None])[0],
                    rtol=1e-5,
                    atol=1e-7,
                )
                obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
                assert np.isfinite(reward) and not (terminated or truncated)
            env.close()
    if name == "cartpole":  # a test law's environment from the kwargs the metadata keeps
        far = gym.make(ENV_IDS[name], **icil["gymnasium"]["envs"]["test-far"])
        assert far.reset(seed=0)[0].shape == (8,)
        np.testing.assert_array_equal(
            far.get_wrapper_attr("features").factors, suite.env("test-far", 3).factors
        )


def test_a_policy_scores_in_the_recovered_test_environment_what_icil_evaluate_scores(
    tmp_path, root, capsys, monkeypatch
):
    """Collect, export, read back from Minari, train, ``icil evaluate``: the same returns in the
    environments Minari recovers (Acrobot: every episode is ``icil evaluate``'s; noise_std=0)."""
    icil = functools.partial(run_icil, capsys)
    monkeypatch.chdir(tmp_path)
    suite = get_suite("acrobot", noise_std=0.0)
    collect_to_dir(suite, n_traj=1, seed=0, out=tmp_path / "ds")
    done = icil("export", "ds", "icil/acro", "--to", "minari", "--minari-root", str(root), "--run-seed", "5")
    assert done.returncode == 0, done.stderr
    assert "run 5's test environment: recover_environment(eval_env=True)" in done.stdout
    ids = ["icil/acro-train0/expert-v0", "icil/acro-train1/expert-v0"]
    done = icil("collect", "--from-minari", ",".join(ids), "--out", "back", "--minari-root", str(root))
    assert done.returncode == 0, done.stderr
    back = load_dataset(tmp_path / "back")
    assert back.manifest["suite"] == suite.to_json() and back.manifest["run_seed"] == 5
    train = ["train", "--method", "bc", "--data", "back", "--steps", "50", "--seeds", "2,5", "--out", "p"]
    assert icil(*train).returncode == 0
    done = icil("evaluate", "--policy", "p", "--envs", "test,train1", "--episodes", "3")
    assert done.returncode == 0, done.stderr
    rows = pd.read_csv(tmp_path / "p" / "evaluation.csv").set_index(["seed", "env"])

    policy = Policy.load(tmp_path / "p")
    run = policy.seeds.index(5)

    def act(obs):
        return policy.act(obs[None])[run, 0]

    test_env = minari.load_dataset(ids[0]).recover_environment(eval_env=True)
    train1 = minari.load_dataset(ids[1]).recover_environment()
    for env, env_name in ((test_env, "test"), (train1, "train1")):
        returns = play(env, act, evaluation_seeds(5, 3))
        assert np.mean(returns) == rows.loc[(5, env_name), "return"], env_name
    assert rows.loc[(2, "test"), "factors"] != rows.loc[(5, "test"), "factors"]  # run 5's own test env


def test_cartpole_with_its_default_noise_one_evaluation_episode(
    tmp_path, root, cartpole_data, cartpole_suite
):
    """CartPole's first evaluation episode, with the paper's noise, for a policy on noise-free columns
    (the spurious copy of the pole's angular velocity): the same return as ``evaluate_act``'s."""
    manifest = {"suite": cartpole_suite.to_json()}
    ids = export_minari(save_dataset(tmp_path / "ds", cartpole_data, manifest), "icil/cp", root, run_seed=7)
    env = minari.load_dataset(ids[0]).recover_environment(eval_env=True)

    def rule(obs):
        return (np.asarray(obs)[..., 6] > 0).astype(np.int64)

    for run_seed, env_ in ((7, env), (0, gym.make(ENV_IDS["cartpole"], env="test", run_seed=0))):
        rows = evaluate_act(rule, cartpole_suite, envs=("test",), episodes=1, seed=run_seed)
        assert play(env_, rule, evaluation_seeds(run_seed, 1)) == [rows["return"][0]]


# --------------------------------------------------------------------------- no gymnasium environment


def tiny_frames() -> EpisodeFrames:
    rng = np.random.default_rng(0)
    builder = EpisodeFrames()
    for env_id in range(2):
        for episode, steps in enumerate((5, 3)):
            builder.add_episode(
                rng.integers(0, 256, size=(steps + 1, 84, 84), dtype=np.uint8),
                rng.integers(0, 9, size=steps),
                rng.normal(size=steps),
                env_id,
                episode,
                terminated=episode == 0,
                truncated=episode == 1,
            )
    return builder.build(("train0", "train1"), 9)


def test_frames_record_no_environment_and_come_back_as_frames(tmp_path, root, capsys, monkeypatch):
    icil = functools.partial(run_icil, capsys)
    demos = tiny_frames()
    manifest = {
        "suite": PixelSuite("beamrider").to_json(),
        "seed": 4,
        "n_traj": 2,
        "expert": {"algo": "qr-dqn"},
    }
    save_frame_dataset(tmp_path / "frames", demos, manifest)
    done = icil("export", str(tmp_path / "frames"), "icil/br", "--to", "minari", "--minari-root", str(root))
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stdout.splitlines() if "gymnasium environment" in line]
    assert len(lines) == 1 and lines[0].startswith("no gymnasium environment recorded (env_spec is None)")
    assert "beamrider" in lines[0]
    dataset = minari.load_dataset("icil/br-train1/expert-v0")
    assert dataset.observation_space == gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    assert dataset.env_spec is None and "no_gymnasium" in dataset.storage.metadata["icil"]
    assert "No gymnasium environment" in dataset.storage.metadata["description"]
    with pytest.raises(ValueError, match="env_spec is None"):
        dataset.recover_environment(eval_env=True)
    part = demos.for_env(1)
    first = next(dataset.iterate_episodes())
    np.testing.assert_array_equal(
        first.observations[:-1], part.frames[part.obs_frames[part.episode_ids == 0]]
    )

    done = icil("collect", "--from-minari", "icil/br-train0/expert-v0,icil/br-train1/expert-v0",
                "--out", str(tmp_path / "back"), "--minari-root", str(root))  # fmt: skip
    assert done.returncode == 0, done.stderr
    back = load_frame_dataset(tmp_path / "back")
    assert back.manifest["suite"] == PixelSuite("beamrider").to_json() and back.manifest["seed"] == 4
    assert back.transitions.env_names == ("train0", "train1")
    np.testing.assert_array_equal(back.transitions.obs, demos.obs)
    np.testing.assert_array_equal(back.transitions.next_obs, demos.next_obs)
    for field in ("actions", "rewards", "terminated", "truncated", "env_ids", "episode_ids", "timesteps"):
        np.testing.assert_array_equal(getattr(back.transitions, field), getattr(demos, field), err_msg=field)


def test_clinical_cohorts_record_no_environment_and_their_filled_fields(tmp_path, root):
    pytest.importorskip("icu_sepsis")
    from icil.suites.clinical import get_clinical_suite

    suite = get_clinical_suite(n_patients=4)
    cohorts = suite.cohorts(0)
    exported = export_to_minari(
        save_dataset(tmp_path / "icu", cohorts.train, suite.manifest(0)), "icil/icu", root
    )
    assert exported.ids == ["icil/icu-hospital-1/expert-v0", "icil/icu-hospital-2/expert-v0"]
    assert exported.note.startswith(
        "no gymnasium environment recorded (env_spec is None): suite icu-hospitals"
    )
    assert "rewards and truncated are not in the source" in exported.note and "\n" not in exported.note
    dataset = minari.load_dataset(exported.ids[0])
    assert dataset.env_spec is None and dataset.storage.metadata["icil"]["filled"].keys() == {
        "rewards",
        "truncated",
    }
    for episode in dataset.iterate_episodes():
        assert not episode.rewards.any() and episode.terminations[-1] and not episode.truncations.any()
    back = import_minari(exported.ids, root)
    assert back.transitions.rewards is None and back.transitions.truncated is None  # not invented
    assert back.manifest["suite"] == suite.to_json()
    for field in ("obs", "actions", "next_obs", "terminated", "env_ids", "episode_ids", "timesteps"):
        np.testing.assert_array_equal(getattr(back.transitions, field), getattr(cohorts.train, field))


def test_a_table_records_no_environment(tmp_path, root, capsys):
    icil = functools.partial(run_icil, capsys)
    rows = [
        {
            "site": site,
            "stay_id": stay,
            "hour": hour,
            "action": (stay + hour) % 2,
            "x1": float(hour),
            "x2": stay + 0.5,
        }
        for site in ("A", "B")
        for stay, length in ((10, 3), (11, 2))
        for hour in range(length)
    ]
    pd.DataFrame(rows).to_csv(tmp_path / "stays.csv", index=False)
    table = [
        "collect",
        "--from-table",
        str(tmp_path / "stays.csv"),
        "--covariates",
        "x1,x2",
        "--history",
        "2",
    ]
    assert icil(*table, "--out", str(tmp_path / "tab")).returncode == 0
    done = icil("export", str(tmp_path / "tab"), "icil/tab", "--to", "minari", "--minari-root", str(root))
    assert done.returncode == 0, done.stderr
    assert re.search(r"no gymnasium environment recorded .*a table of logged stays .*stays\.csv", done.stdout)
    back = import_minari(["icil/tab-A/expert-v0", "icil/tab-B/expert-v0"], root)
    assert back.transitions.env_names == ("A", "B") and back.manifest["table"]["history"] == 2


# --------------------------------------------------------------------------- reading env_spec back


@pytest.mark.filterwarnings("ignore:`eval_env` is set to None:UserWarning")
def test_a_minari_recording_of_an_icil_environment_reads_back_its_suite(root):
    """No icil metadata: Minari's own DataCollector around ``gymnasium.make(icil id, ...)``."""
    from minari import DataCollector

    env = DataCollector(gym.make(ENV_IDS["acrobot"], env="train1", run_seed=2, n_spurious=4))
    for seed in range(2):
        env.reset(seed=seed)
        for _ in range(500):
            if any(env.step(env.action_space.sample())[2:4]):
                break
    env.create_dataset("ext/acrobot/random-v0", algorithm_name="random", author="icil tests",
                       author_email="-", code_permalink="-", description="random play")  # fmt: skip
    back = import_minari(["ext/acrobot/random-v0"], root)
    suite = get_suite("acrobot", n_spurious=4)
    assert back.transitions.env_names == ("train1",) and back.transitions.obs_dim == suite.obs_dim
    assert back.manifest["suite"] == suite.to_json() and back.manifest["run_seed"] == 2
    assert back.manifest["environments"]["train1"] == suite.env("train1", 2).to_json()


# --------------------------------------------------------------------------- the docs and the refusals


def test_the_docs_five_lines_for_d3rlpy(tmp_path, root, cartpole_data, cartpole_suite, monkeypatch):
    """docs/minari.md's snippet, run with a stand-in for d3rlpy (not installed here) that keeps what it gets."""
    export_minari(
        save_dataset(tmp_path / "ds", cartpole_data, {"suite": cartpole_suite.to_json()}),
        "icil/cartpole",
        root,
    )
    snippet = re.search(
        r"## The five lines a d3rlpy user needs\n\n```python\n(.*?)```", DOCS.read_text(), re.S
    )
    code = snippet.group(1)
    assert len(code.strip().splitlines()) == 5
    got: dict = {}
    stub = types.ModuleType("d3rlpy")
    stub.dataset = types.SimpleNamespace(
        MDPDataset=lambda *args, **kwargs: got.update(args=args, kwargs=kwargs)
    )
    stub.metrics = types.SimpleNamespace(EnvironmentEvaluator=lambda env: env)

    class Algo:
        def fit(self, dataset, n_steps, evaluators):
            got.update(evaluators=evaluators)

    stub.algos = types.SimpleNamespace(DiscreteBCConfig=lambda: types.SimpleNamespace(create=Algo))
    monkeypatch.setitem(sys.modules, "d3rlpy", stub)
    exec(compile(code, str(DOCS), "exec"), {})
    observations, actions, rewards, terminals = got["args"]
    np.testing.assert_array_equal(observations, cartpole_data.obs)
    np.testing.assert_array_equal(actions, cartpole_data.actions)
    np.testing.assert_array_equal(got["kwargs"]["timeouts"], cartpole_data.truncated)
    assert len(rewards) == len(terminals) == len(cartpole_data)
    test_env = got["evaluators"]["test"]
    assert test_env.spec.kwargs["env"] == "test" and test_env.observation_space.shape == (8,)


def test_the_run_seed_is_checked(tmp_path, root, cartpole_data, capsys):
    path = save_dataset(tmp_path / "ds", cartpole_data, {"suite": get_suite("cartpole").to_json()})
    with pytest.raises(IcilError, match="run_seed must be a non-negative integer, got -1"):
        export_minari(path, "icil/cp", root, run_seed=-1)
    done = run_icil(capsys, "export", str(path), "icil/cp", "--to", "minari", "--run-seed", "-1")
    assert done.returncode != 0 and "--run-seed must be a whole number" in done.stderr
    assert not root.exists() and "MINARI_DATASETS_PATH" in os.environ
    with pytest.raises(IcilError, match="seed must be a non-negative integer"):
        evaluation_seeds(-1)


def test_a_manifest_suite_that_does_not_fit_the_arrays_is_refused(tmp_path, root, cartpole_data):
    path = save_dataset(
        tmp_path / "ds", cartpole_data, {"suite": get_suite("cartpole", n_spurious=5).to_json()}
    )
    with pytest.raises(
        IcilError, match=r"ds: the manifest's suite cartpole sees 10 observation dimensions .* holds 8"
    ):
        export_minari(path, "icil/cp", root)
    assert not root.exists()
