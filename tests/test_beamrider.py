"""BeamRider on pixels: the preprocessing and camera rotation on frames from the real emulator, the
frame stack, and the CPU PPO expert (a few updates, resume, export, validation)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("ale_py")

from ale_py.vector_env import AtariVectorEnv

from icil.envs.rotated import AtariGames, AtariSettings, FrameStack, downsample, rotate
from icil.errors import IcilError
from icil.experts.atari import CNNShape, load_atari_expert, run_atari_episodes
from icil.experts.ppo_atari import (
    CURVE_FILE,
    PPOSettings,
    generalized_advantages,
    train_atari_ppo,
)

NO_RESET_NOISE = AtariSettings(noop_max=0, fire_reset=False)


def random_actions(steps: int, count: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 9, size=(steps, count))


def test_upright_frames_are_ale_vector_env_frames_to_one_grey_level():
    vector = AtariVectorEnv(
        "beam_rider", 1, noop_max=0, use_fire_reset=False, reward_clipping=False, stack_num=1, num_threads=1
    )
    theirs, _ = vector.reset(seed=0)
    games = AtariGames(1, 0.0, NO_RESET_NOISE)
    ours, _ = games.reset(np.array([0]))
    assert np.abs(theirs[0, -1].astype(int) - ours[0]).max() <= 1
    rewarded = 0
    for action in random_actions(300, 1):
        theirs, their_reward, *_ = vector.step(action)
        ours, _, our_reward, _, _ = games.step(action, np.array([True]))
        assert np.abs(theirs[0, -1].astype(int) - ours[0]).max() <= 1
        assert their_reward[0] == our_reward[0]
        rewarded += our_reward[0] > 0
    vector.close()
    assert rewarded > 0  # the comparison saw the game score


def test_the_camera_turns_the_frame_but_not_the_game():
    actions = random_actions(60, 2, seed=1)
    runs = {}
    for degrees in (-10.0, 0.0, 10.0):
        games = AtariGames(2, degrees)
        frames, upright = games.reset(np.array([3, 4]))
        for action in actions:
            frames, upright, *_ = games.step(action, np.ones(2, bool))
        runs[degrees] = (frames.copy(), upright.copy())
    # the emulator does not see the camera: the same upright frames at every angle
    assert np.array_equal(runs[10.0][1], runs[0.0][1]) and np.array_equal(runs[-10.0][1], runs[0.0][1])
    assert runs[0.0][0] is not None and np.array_equal(runs[0.0][0], runs[0.0][1])
    upright = runs[0.0][1][0]

    def similarity(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.corrcoef(a.ravel().astype(float), b.ravel().astype(float))[0, 1])

    for degrees in (10.0, -10.0):
        seen = runs[degrees][0][0]
        assert not np.array_equal(seen, upright)
        # +10 degrees is the upright view turned counter-clockwise, not clockwise
        assert similarity(seen, rotate(upright, degrees)) > similarity(seen, rotate(upright, -degrees)) + 0.1


def test_rotation_is_counter_clockwise_about_the_centre():
    frame = np.zeros((210, 160), dtype=np.uint8)
    frame[105, 140] = 255  # right of the centre (80, 105)
    turned = rotate(frame, 90.0)
    row, col = np.unravel_index(np.argmax(turned), turned.shape)
    assert abs(col - 80) <= 1 and row < 105 - 30  # now above the centre
    assert np.array_equal(rotate(frame, 0.0), frame)


def test_downsampling_is_area_averaging():
    flat = np.full((210, 160), 77, dtype=np.uint8)
    assert np.array_equal(downsample(flat), np.full((84, 84), 77, dtype=np.uint8))
    # exact area averaging: split every pixel into n_out x n_out cells, average n_in x n_in cells
    frame = np.random.default_rng(0).integers(0, 256, size=(21, 16)).astype(np.uint8)
    cells = np.repeat(np.repeat(frame.astype(float), 8, axis=0), 6, axis=1)  # (168, 96)
    expected = cells.reshape(8, 21, 6, 16).mean(axis=(1, 3))
    assert np.array_equal(downsample(frame, (8, 6)), np.rint(expected).astype(np.uint8))


def test_resets_are_seeded():
    first, second = AtariGames(2, 10.0), AtariGames(2, 10.0)
    a, _ = first.reset(np.array([5, 6]))
    b, _ = second.reset(np.array([5, 6]))
    assert np.array_equal(a, b)
    actions = random_actions(40, 2, seed=2)
    for action in actions:
        a, *_ = first.step(action, np.ones(2, bool))
        b, *_ = second.step(action, np.ones(2, bool))
    assert np.array_equal(a, b)
    with pytest.raises(IcilError, match=r"actions must be in 0\.\.8"):
        first.step(np.array([9, 0]), np.ones(2, bool))


def test_frame_stack_pads_with_zeros_and_keeps_finished_games():
    stack = FrameStack(2)
    frames = np.stack([np.full((84, 84), v, dtype=np.uint8) for v in (1, 2)])
    out = stack.reset(frames)
    assert out.shape == (2, 4, 84, 84) and not out[:, :3].any() and (out[:, 3] == frames).all()
    out = stack.push(frames + 10, np.array([True, False]))
    assert (out[0, 2] == 1).all() and (out[0, 3] == 11).all()
    assert (out[1, 3] == 2).all() and not out[1, 2].any()


def test_generalized_advantages_stop_at_episode_ends():
    rewards = np.array([[1.0], [0.0], [1.0]])
    values = np.array([[0.5], [0.2], [0.4]])
    dones = np.array([[0.0], [1.0], [0.0]])
    last = np.array([0.3])
    gamma, lam = 0.9, 0.8
    got = generalized_advantages(rewards, values, dones, last, gamma, lam)
    a2 = 1.0 + gamma * 0.3 - 0.4
    a1 = 0.0 - 0.2  # the episode ended at t = 1: no bootstrap, no later advantages
    a0 = (1.0 + gamma * 0.2 - 0.5) + gamma * lam * a1
    assert np.allclose(got[:, 0], [a0, a1, a2])


def needs_torch() -> None:
    pytest.importorskip("torch", reason="the expert's PPO trains with PyTorch (the experts extra)")


TINY = PPOSettings(
    total_steps=3 * 2 * 16, n_envs=2, n_steps=16, network=CNNShape(filters=(4, 8, 8), hidden=16)
)


@pytest.mark.experts
def test_ppo_trains_resumes_and_exports(tmp_path):
    needs_torch()
    run, expert_dir = tmp_path / "run", tmp_path / "expert"
    rows = []
    train_atari_ppo("beamrider", run, TINY, budget_s=0.0, on_update=rows.append)
    assert [r["update"] for r in rows] == [1]
    progress = json.loads((run / "progress.json").read_text())
    assert progress["update"] == 1 and progress["env_steps"] == 32
    train_atari_ppo("beamrider", run, TINY, export_to=expert_dir, on_update=rows.append)
    assert [r["update"] for r in rows] == [1, 2, 3]
    curve = (run / CURVE_FILE).read_text().splitlines()
    assert len(curve) == 4 and curve[0].startswith("update,env_steps")
    assert (run / "learning_curve.png").stat().st_size > 0
    assert rows[-1]["learning_rate"] == pytest.approx(TINY.learning_rate / 3)
    assert np.isfinite([rows[-1]["policy_loss"], rows[-1]["value_loss"]]).all()

    expert = load_atari_expert("beamrider", expert_dir)
    assert expert.shape == TINY.network and expert.metadata["env_steps"] == 96
    result = run_atari_episodes(
        expert.act, expert.settings, 2, seed=0, degrees=10.0, reference_act=expert.act
    )
    assert result.returns.shape == (2,) and (result.lengths > 0).all()
    assert ((result.action_match >= 0) & (result.action_match <= 1)).all()

    # a run killed between checkpoints logged rows past the checkpoint: resuming drops them
    with (run / CURVE_FILE).open("a") as stream:
        stream.write(curve[-1].replace("3,", "4,", 1) + "\n")
    train_atari_ppo("beamrider", run, TINY)  # already at its last update: only trims
    assert (run / CURVE_FILE).read_text().splitlines() == curve

    with pytest.raises(IcilError, match=r"other settings .*n_steps"):
        train_atari_ppo(
            "beamrider", run, PPOSettings(total_steps=96, n_envs=2, n_steps=8, network=TINY.network)
        )


@pytest.mark.experts
def test_bad_checkpoints_and_weights_are_refused(tmp_path):
    needs_torch()
    run = tmp_path / "run"
    train_atari_ppo("beamrider", run, TINY, budget_s=0.0, export_to=tmp_path / "expert")
    (run / "checkpoint.npz").write_bytes(b"not an archive")
    with pytest.raises(IcilError, match="cannot restore the checkpoint"):
        train_atari_ppo("beamrider", run, TINY)
    (run / "progress.json").write_text("{")
    with pytest.raises(IcilError, match="not a PPO progress file"):
        train_atari_ppo("beamrider", run, TINY)

    weights = tmp_path / "expert" / "weights.npz"
    arrays = dict(np.load(weights))
    arrays["Dense_0/kernel"] = arrays["Dense_0/kernel"][:-1]
    np.savez(weights, **arrays)
    with pytest.raises(IcilError, match="Dense_0/kernel has shape"):
        load_atari_expert("beamrider", tmp_path / "expert")
    with pytest.raises(IcilError, match="no trained beamrider expert here"):
        load_atari_expert("beamrider", tmp_path / "nowhere")
    with pytest.raises(IcilError, match="unknown Atari task"):
        load_atari_expert("pong", tmp_path / "expert")


@pytest.mark.experts
def test_the_exported_expert_is_the_trained_network():
    needs_torch()
    import torch

    from icil.experts.atari import AtariExpert
    from icil.experts.ppo_atari import actor_critic, jax_params

    shape = CNNShape(filters=(4, 8, 8), hidden=16)
    torch.manual_seed(0)
    net = actor_critic(shape)
    for parameter in net.parameters():  # PPO's init zeroes the biases and shrinks the policy head
        torch.nn.init.normal_(parameter, std=0.2)
    frames = np.random.default_rng(0).integers(0, 256, size=(5, 4, 84, 84)).astype(np.uint8)
    with torch.no_grad():
        expected = net(torch.from_numpy(frames))[0].numpy()
    expert = AtariExpert("beamrider", shape, jax_params(net), AtariSettings())
    assert np.allclose(expert.logits(frames), expected, atol=1e-4)
