"""Demonstrations on pixels: frames from the real emulator stored once and stacked on the fly, the
dataset format, the engine's mini-batches and BC's CNN trained on them."""

from __future__ import annotations

import json

import jax
import numpy as np
import pandas as pd
import pytest

pytest.importorskip("ale_py")

from icil.data.frames import FrameTransitions, load_frame_dataset, save_frame_dataset
from icil.engine.batching import sample_batch, stack_runs
from icil.engine.training import fit
from icil.envs.rotated import AtariSettings
from icil.errors import IcilError
from icil.methods import METHODS, build_method
from icil.methods.bc import BC
from icil.methods.method import DataSpec
from icil.policy.trained import Policy, from_fit
from icil.suites.collect_frames import collect_frame_demonstrations

CAMERAS = {"train0": 10.0, "train1": -10.0}


def random_act(stacks: np.ndarray) -> np.ndarray:
    # a fixed function of the frames, so collection is reproducible
    return (stacks[:, -1].astype(np.int64).sum(axis=(1, 2)) % 9).astype(np.int64)


@pytest.fixture(scope="module")
def demos() -> FrameTransitions:
    return collect_frame_demonstrations(
        random_act, AtariSettings(), CAMERAS, n_traj=2, seed=0, n_actions=9, max_steps=30
    )


def test_frames_are_stored_once_and_stacked_per_episode(demos):
    assert len(demos) == 2 * 2 * 30 and demos.env_counts().tolist() == [60, 60]
    assert len(demos.frames) == 1 + 4 * 31  # the blank, then each game's 31 frames once
    obs, next_obs = demos.obs, demos.next_obs
    assert obs.shape == (120, 4, 84, 84) and obs.dtype == np.uint8
    starts = np.flatnonzero(demos.timesteps == 0)
    assert len(starts) == 4
    for start in starts:
        assert not obs[start, :3].any() and obs[start, 3].any()  # zeros before the first frame
        episode = slice(start, start + 30)
        assert np.array_equal(next_obs[episode][:-1], obs[episode][1:])
        assert np.array_equal(obs[start + 5, :3], obs[start + 4, 1:])
    assert not demos.terminated.any() and demos.truncated[demos.timesteps == 29].all()
    # the two cameras see the same kind of game through different rotations
    assert not np.array_equal(demos.for_env("train0").obs[0], demos.for_env("train1").obs[0])


def test_collection_is_seeded(demos):
    again = collect_frame_demonstrations(
        random_act, AtariSettings(), CAMERAS, n_traj=2, seed=0, n_actions=9, max_steps=30
    )
    assert np.array_equal(again.obs, demos.obs) and np.array_equal(again.actions, demos.actions)
    other = collect_frame_demonstrations(
        random_act, AtariSettings(), CAMERAS, n_traj=2, seed=1, n_actions=9, max_steps=30
    )
    assert not np.array_equal(other.obs, demos.obs)


def test_dataset_round_trip_and_bad_files(demos, tmp_path):
    path = save_frame_dataset(tmp_path / "beamrider", demos, {"suite": {"name": "beamrider"}})
    loaded = load_frame_dataset(path).transitions
    assert np.array_equal(loaded.obs, demos.obs) and np.array_equal(loaded.next_obs, demos.next_obs)
    assert np.array_equal(loaded.actions, demos.actions) and np.array_equal(loaded.env_ids, demos.env_ids)
    with pytest.raises(IcilError, match="not empty"):
        save_frame_dataset(path, demos, {})
    manifest = json.loads((path / "manifest.json").read_text())
    (path / "manifest.json").write_text(json.dumps({**manifest, "observation": "vectors"}))
    with pytest.raises(IcilError, match="not a frame dataset"):
        load_frame_dataset(path)
    (path / "manifest.json").write_text(json.dumps(manifest))
    (path / "train1.npz").write_bytes(b"garbage")
    with pytest.raises(IcilError, match=r"train1\.npz: not a readable \.npz"):
        load_frame_dataset(path)


def test_bad_frame_transitions_name_the_field(demos):
    rows = demos.row_arrays()
    names = {"env_names": demos.env_names, "n_actions": 9}
    bad_index = rows["obs_frames"].copy()
    bad_index[7, 2] = len(demos.frames)
    with pytest.raises(IcilError, match=r"'obs_frames' outside \[0, \d+\) in rows 7"):
        FrameTransitions(demos.frames, **{**rows, "obs_frames": bad_index}, **names)
    lit = demos.frames.copy()
    lit[0, 0, 0] = 1
    with pytest.raises(IcilError, match="blank"):
        FrameTransitions(lit, **rows, **names)
    with pytest.raises(IcilError, match="'frames' must be uint8"):
        FrameTransitions(demos.frames.astype(np.float32), **rows, **names)


def test_mini_batches_gather_the_stacks(demos):
    spec = DataSpec.of(demos)
    assert spec.obs_shape == (4, 84, 84)
    data = jax.tree.map(lambda x: x[0], stack_runs([demos], spec))
    key = jax.random.PRNGKey(3)
    batch = sample_batch(data, key, 16, balanced_envs=False)
    index = np.asarray(jax.random.randint(key, (16,), 0, data.n_valid))  # sample_batch's own draw
    assert np.array_equal(np.asarray(batch.obs), demos.obs[index])
    assert np.array_equal(np.asarray(batch.next_obs), demos.next_obs[index])
    assert np.array_equal(np.asarray(batch.actions), demos.actions[index])


@pytest.mark.slow  # 80 CNN updates and their compile: about 50 s (the grid test below trains BC too)
def test_bc_on_frames_fits(demos):
    bc = build_method("bc", DataSpec.of(demos), {"steps": 40, "batch_size": 32})
    result = fit(bc, [demos], seeds=[0, 1], chunk_steps=10)
    accuracy = np.asarray([entry["accuracy"] for entry in result.history])
    assert accuracy[-1].mean() > accuracy[0].mean() + 0.1  # it learns the frames -> action function


def test_a_policy_on_frames_saves_loads_and_acts(demos, tmp_path):
    spec = DataSpec.of(demos)
    bc = build_method("bc", spec, {})
    states = jax.vmap(bc.init)(jax.random.split(jax.random.PRNGKey(0), 2))
    policy = Policy(bc, jax.vmap(bc.policy_params)(states), (0, 1))
    policy.save(tmp_path / "policy")
    loaded = Policy.load(tmp_path / "policy")
    assert loaded.method.spec == spec
    actions = loaded.act(demos.obs[:10])
    assert actions.shape == (2, 10) and np.array_equal(actions, policy.act(demos.obs[:10]))
    with pytest.raises(IcilError, match="uint8 frame stacks"):
        loaded.act(demos.obs[:10].astype(np.float32))


def test_rcal_on_frames_takes_a_few_updates(demos):
    rcal = build_method("rcal-irm", DataSpec.of(demos), {"steps": 3, "batch_size": 16})
    result = fit(rcal, [demos], seeds=[0], chunk_steps=1)  # one update compiled, run 3 times
    assert [h["step"] for h in result.history] == [1, 2, 3]
    assert np.isfinite(result.history[-1]["loss"]).all()


@pytest.mark.slow  # two whole games on the emulator through the CLI: about 20 s
def test_collect_and_train_on_frames_from_the_command_line(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from icil import cli
    from icil.experts import atari
    from icil.experts.atari import CNNShape, init_params, save_atari_expert

    shape = CNNShape(filters=(4, 8, 8), hidden=16)
    save_atari_expert(
        tmp_path / "experts" / "beamrider", "beamrider", shape, init_params(shape, jax.random.key(0)), {}
    )
    monkeypatch.setattr(atari, "WEIGHTS_ROOT", tmp_path / "experts")
    runner = CliRunner()
    data = tmp_path / "demos"
    result = runner.invoke(cli.app, ["collect", "--suite", "beamrider", "--n-traj", "1", "--out", str(data)])
    assert result.exit_code == 0, result.output
    loaded = load_frame_dataset(data)
    assert (
        loaded.transitions.env_names == ("train0", "train1")
        and loaded.manifest["suite"]["name"] == "beamrider"
    )
    assert loaded.transitions.terminated.sum() == 2  # one whole game per camera, to game over
    policy = tmp_path / "bc"
    args = ["train", "--method", "bc", "--data", str(data), "--steps", "2", "--out", str(policy)]
    result = runner.invoke(cli.app, args)
    assert result.exit_code == 0, result.output
    assert Policy.load(policy).method.spec.obs_shape == (4, 84, 84)
    result = runner.invoke(cli.app, ["evaluate", "--policy", str(policy), "--data", str(data)])
    assert isinstance(result.exception, IcilError) and "a dataset of frame stacks" in str(result.exception)
    result = runner.invoke(
        cli.app, ["evaluate", "--policy", str(policy), "--episodes", "1", "--envs", "train1"]
    )
    assert result.exit_code == 0, result.output
    rows = pd.read_csv(policy / "evaluation.csv")
    assert rows["env"].tolist() == ["train1"] and rows["camera_degrees"].tolist() == [-10.0]
    assert rows["action_match"].between(0, 1).all() and rows["normalized_return"].isna().all()


def test_edm_on_frames_samples_in_pixel_space(demos):
    spec = DataSpec.of(demos)
    with pytest.raises(
        IcilError, match=r"10000 frame stacks takes 1\.1 GB per run; set sgld_buffer_size to at most 4755"
    ):
        build_method("edm", spec, {})
    edm = build_method("edm", spec, {"steps": 3, "batch_size": 8, "sgld_buffer_size": 32, "sgld_steps": 2})
    result = fit(edm, [demos], seeds=[0], chunk_steps=3)
    buffer = np.asarray(result.state.buffer[0])
    assert buffer.shape == (32, 4, 84, 84) and np.isfinite(buffer).all()
    assert buffer.min() > -0.1 and buffer.max() < 1.1  # chains start in U(0, 1), the scaled pixels' range
    assert np.isfinite(result.history[-1]["loss"]).all()


# ValueDICE-IRM adds only the orthogonal regulariser to these networks: about 20 s more, kept out of CI
@pytest.mark.parametrize("name", ["valuedice", pytest.param("valuedice-irm", marks=pytest.mark.slow)])
def test_valuedice_on_frames_takes_a_few_updates(demos, name):
    spec = DataSpec.of(demos)
    with pytest.raises(IcilError, match="normalize_states is for vector states"):
        build_method(name, spec, {"normalize_states": True})
    method = build_method(name, spec, {"steps": 3, "batch_size": 8})
    # a chunk of frame updates is unrolled (``frame_block``): one update compiled, run 3 times
    result = fit(method, [demos], seeds=[0], chunk_steps=1)
    last = result.history[-1]
    assert all(np.isfinite(last[key]).all() for key in ("loss", "actor_loss", "gradient_penalty"))
    assert last["gradient_penalty"][0] > 0  # the penalty sees the pixels' gradient, not a constant
    logits = Policy(method, jax.vmap(method.policy_params)(result.state), (0,)).logits(demos.obs[:5])
    assert logits.shape == (1, 5, 9)


def test_the_gradient_penalty_on_frames_is_the_one_on_the_flattened_inputs():
    from icil.methods.valuedice import gradient_penalty

    rng = np.random.default_rng(0)
    pixels, actions = rng.random((6, 4, 84, 84), np.float32), rng.random((6, 9), np.float32)
    weights = rng.normal(size=4 * 84 * 84 + 9).astype(np.float32) / 100

    def on_vectors(z):
        return jax.numpy.tanh(z) @ weights

    flat = np.concatenate([pixels.reshape(6, -1), actions], axis=1)
    pair = gradient_penalty(
        lambda p: on_vectors(jax.numpy.concatenate([p[0].reshape(6, -1), p[1]], 1)), (pixels, actions)
    )
    np.testing.assert_allclose(pair, gradient_penalty(on_vectors, flat), rtol=1e-5)


def test_patch_transposed_conv_is_the_transposed_convolution():
    from icil.methods.nets import PatchTransposedConv

    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 3, 4, 5)).astype(np.float32)
    for kernel, stride in ((3, 1), (4, 2), (8, 4)):
        layer = PatchTransposedConv(6, kernel, stride)
        params = layer.init(jax.random.PRNGKey(0), x)
        params = jax.tree.map(lambda p: rng.normal(size=p.shape).astype(np.float32), params)
        k, b = np.asarray(params["params"]["kernel"]), np.asarray(params["params"]["bias"])
        expected = np.zeros((2, (3 - 1) * stride + kernel, (4 - 1) * stride + kernel, 6), np.float32) + b
        for h in range(3):  # the definition: each input pixel adds its kernel-weighted patch
            for w in range(4):
                patch = np.einsum("nc,ijcf->nijf", x[:, h, w], k)
                expected[:, h * stride : h * stride + kernel, w * stride : w * stride + kernel] += patch
        np.testing.assert_allclose(np.asarray(layer.apply(params, x)), expected, rtol=1e-4, atol=1e-4)


def test_icil_initialises_convolutions_with_flax_lecun_normal(demos):
    from icil.methods.icil import init_dense_params

    icil = build_method("icil", DataSpec.of(demos), {"ebm_buffer_size": 16})
    templates = icil.param_templates()["nets"]
    params = init_dense_params(templates, jax.random.PRNGKey(0))
    first_conv = np.asarray(params["phi"]["params"]["Conv_0"]["kernel"])  # (8, 8, 4, 32)
    assert first_conv.shape == (8, 8, 4, 32) and abs(first_conv.std() - (1 / 256) ** 0.5) < 0.005
    stacked = np.asarray(params["mu"]["params"]["Conv_1"]["kernel"])  # (2 envs, 4, 4, 32, 64)
    assert stacked.shape == (2, 4, 4, 32, 64) and abs(stacked.std() - (1 / 512) ** 0.5) < 0.002
    last = np.asarray(params["psi"]["params"]["PatchTransposedConv_2"]["kernel"])  # (8, 8, 32, 4)
    assert abs(last.std() - (1 / (8 * 8 * 32)) ** 0.5) < 0.003
    assert np.abs(first_conv).max() <= 2 * (1 / 256) ** 0.5 / 0.8796 + 1e-6  # truncated at 2 sigma


@pytest.mark.slow  # compiles ICIL's CNNs and decoder: about 20 s
def test_icil_on_frames_decodes_stacks_and_models_the_newest_frame(demos):
    spec = DataSpec.of(demos)
    config = {"steps": 3, "batch_size": 16, "ebm_steps": 3, "ebm_batch_size": 16, "ebm_buffer_size": 64}
    icil = build_method("icil", spec, config)
    assert icil.energy_dim == 42 * 42
    view = np.asarray(icil.energy_view(demos.obs[:2]))
    newest = demos.obs[:2, -1].astype(np.float32) / 255
    np.testing.assert_allclose(view[0, :3], newest[0, :2, :6].reshape(2, 3, 2).mean(axis=(0, 2)), atol=1e-6)
    nets = icil.init_nets(jax.random.PRNGKey(0))
    decoded = icil.psi.apply(nets["psi"], np.zeros((5, 2 * icil.config.rep_size), np.float32))
    assert decoded.shape == (5, 4, 84, 84)

    result = fit(icil, [demos], seeds=[0], chunk_steps=3)
    energy, policy = result.history[0], result.history[-1]
    assert energy["phase"] == "energy" and policy["phase"] == "policy"
    for name in ("loss_pi", "loss_dyn", "loss_inv", "loss_mi", "loss_energy"):
        assert np.isfinite(policy[name]).all(), name
    assert policy["loss_dyn"][0] > 100  # the squared error summed over a stack's 28,224 pixels
    assert np.asarray(result.state.energy.buffer[0]).shape == (64, 42 * 42)
    fresh = np.asarray(icil.init(jax.random.PRNGKey(0)).energy.buffer)
    assert fresh.min() >= 0 and fresh.max() <= 1  # chains start in U(0, 1), the scaled pixels' range
    trained = Policy(icil, jax.vmap(icil.policy_params)(result.state), (0,))
    assert trained.act(demos.obs[:4]).shape == (1, 4)
    with pytest.raises(IcilError, match="ebm_frame_pool"):
        build_method("icil", spec, {"ebm_frame_pool": 5})


BEAMRIDER_GRID = """
experiment = "figure3"
suites = ["beamrider"]
methods = ["bc"]
n_traj = [1]
n_spurious = [0]
ablations = ["full"]
runs = 1
episodes = 2
steps = 2
eval_envs = ["test", "train0"]

[suite_options]
max_steps = 40
"""


class VectorOnlyBC(BC):
    """A method added for vector observations only (``runs_on_frames`` False)."""

    name = "bc-vectors"
    runs_on_frames = False


def test_a_beamrider_grid_trains_on_the_experts_games_and_scores_the_cameras(tmp_path, monkeypatch):
    from icil.experiments.report.figures import report_directory
    from icil.experiments.run.runner import run_grid
    from icil.experiments.spec.grid import load_grid
    from icil.experiments.spec.known import check_known
    from icil.suites.pixels import PIXEL_TASKS

    grid_file = tmp_path / "grid.toml"
    grid_file.write_text(BEAMRIDER_GRID)
    grid = load_grid("figure3", file=grid_file)
    check_known(grid)
    table = run_grid(grid, tmp_path / "results")[0]
    assert table == tmp_path / "results" / "figure3" / "beamrider" / "results.csv"
    rows = pd.read_csv(table)
    assert rows["status"].eq("ok").all(), rows["error"].tolist()
    assert rows["env"].tolist() == ["test", "train0"] and rows["test_factors"].tolist() == [0, 10]
    task = PIXEL_TASKS["beamrider"]  # the shipped expert's measured reference normalizes the returns
    expected = (rows["return"] - task.random_return) / (task.expert_return - task.random_return)
    np.testing.assert_allclose(rows["normalized_return"], expected)
    assert rows["action_match"].between(0, 1).all()
    assert (table.parent / "figure3_beamrider.png") in report_directory(tmp_path / "results")

    # every shipped method runs on frames; one added for vectors only is refused by name
    monkeypatch.setitem(METHODS, "bc-vectors", f"{__name__}:VectorOnlyBC")
    on_vectors_only = load_grid("figure3", file=grid_file, methods=["bc-vectors"])
    with pytest.raises(IcilError, match="bc-vectors does not run on frame stacks"):
        check_known(on_vectors_only)
    with pytest.raises(IcilError, match="bc-vectors does not run on frame stacks"):
        VectorOnlyBC(VectorOnlyBC.Config(), DataSpec(4 * 84 * 84, 9, ("train0",), (4, 84, 84)))
    with pytest.raises(IcilError, match="give them to --suite alone"):
        load_grid("figure3", suites=["beamrider", "cartpole"])
    quick = load_grid("figure3", suites=["beamrider"], quick=True)
    assert quick.methods == ("bc", "edm", "icil") and quick.n_traj == (1, 5, 20) and quick.runs == 3


def test_returns_are_normalized_only_by_the_reference_of_the_same_weights():
    from icil.suites.pixels import PIXEL_TASKS, PixelSuite

    task = PIXEL_TASKS["beamrider"]
    suite = PixelSuite("beamrider")
    assert suite.normalize(task.expert_return, task.expert_env_steps) == pytest.approx(1.0)
    with pytest.raises(IcilError, match="no measured reference return"):
        suite.normalize(600.0, task.expert_env_steps + 1)
    with pytest.raises(IcilError, match="max_steps must be a whole number"):
        PixelSuite("beamrider", max_steps=0)


def test_a_beamrider_cell_goes_stale_when_the_shipped_weights_change(tmp_path, monkeypatch):
    from icil.experiments.spec.grid import load_grid
    from icil.experts import atari
    from icil.experts.atari import CNNShape, init_params, save_atari_expert

    cell = load_grid("figure3", suites=["beamrider"], quick=True).cells()[0]
    shipped = cell.config_hash()
    shape = CNNShape(filters=(4, 8, 8), hidden=16)
    save_atari_expert(tmp_path / "beamrider", "beamrider", shape, init_params(shape, jax.random.key(0)), {})
    monkeypatch.setattr(atari, "WEIGHTS_ROOT", tmp_path)
    assert cell.config_hash() != shipped  # another demonstrator: the cell runs again


def test_collect_cuts_a_pixel_suites_games_at_its_max_steps_as_a_grid_does(tmp_path, monkeypatch):
    """``icil.collect`` records the games a grid's cell trains on: the suite's ``max_steps`` cuts
    both (the manifest records it, so whole games would not be the dataset it describes)."""
    import icil
    from icil.experts import atari
    from icil.experts.atari import CNNShape, init_params, save_atari_expert
    from icil.suites.pixels import PixelSuite

    shape = CNNShape(filters=(4, 8, 8), hidden=16)
    save_atari_expert(tmp_path / "beamrider", "beamrider", shape, init_params(shape, jax.random.key(0)), {})
    monkeypatch.setattr(atari, "WEIGHTS_ROOT", tmp_path)
    suite = PixelSuite("beamrider", max_steps=20)
    dataset = icil.collect(suite, n_traj=1, seed=2)
    collected = dataset.transitions
    assert dataset.manifest["suite"]["max_steps"] == 20
    # one game per camera, cut by the frame limit (20 agent steps, the reset's no-ops included)
    assert collected.truncated.sum() == 2 and not collected.terminated.any()
    assert 0 < collected.env_counts().max() <= 20
    in_a_grid = suite.demonstrations(1, 2)  # a grid's cell trains on these
    np.testing.assert_array_equal(collected.frames, in_a_grid.frames)
    for name, array in in_a_grid.row_arrays().items():
        np.testing.assert_array_equal(getattr(collected, name), array, err_msg=name)


def test_a_stopped_frame_evaluation_reads_back_its_finished_rows(demos, tmp_path, monkeypatch):
    """Games on pixels take up to an hour per run here: each finished (run, camera) row is kept,
    and read back only for the same parameters and games."""
    from icil.evaluation import frames as evaluate_frames
    from icil.suites.pixels import PixelSuite

    suite = PixelSuite("beamrider", max_steps=20)
    bc = build_method("bc", DataSpec.of(demos), {"steps": 2, "batch_size": 16})
    policy = from_fit(bc, fit(bc, [demos], seeds=[0, 1], chunk_steps=2).state, (0, 1), {})
    saved = tmp_path / "evaluation"
    played = evaluate_frames.evaluate_frame_policy(policy, suite, ["test", "train0"], 2, saved)
    assert sorted(p.name for p in saved.iterdir()) == [
        "run0_test.json",
        "run0_train0.json",
        "run1_test.json",
        "run1_train0.json",
    ]
    (saved / "run1_train0.json").unlink()  # stopped during run 1's last games
    games = []
    real = evaluate_frames.run_atari_episodes
    monkeypatch.setattr(evaluate_frames, "run_atari_episodes", lambda *a: games.append(a[4]) or real(*a))
    resumed = evaluate_frames.evaluate_frame_policy(policy, suite, ["test", "train0"], 2, saved)
    assert games == [10.0]  # only the missing row's camera was played again
    pd.testing.assert_frame_equal(resumed, played)
    # other parameters (another training) play every game again
    other = Policy(bc, jax.tree.map(lambda x: x + 1e-3, policy.params), (0, 1))
    games.clear()
    evaluate_frames.evaluate_frame_policy(other, suite, ["test", "train0"], 2, saved)
    assert len(games) == 4


@pytest.mark.parametrize("name", ["bc-vrex", "bc-groupdro", "bc-coral"])
def test_the_invariance_baselines_train_save_and_act_on_frames(demos, name, tmp_path):
    method = build_method(name, DataSpec.of(demos), {"steps": 2, "batch_size": 16})
    result = fit(method, [demos], seeds=[0], chunk_steps=1)
    assert np.isfinite(result.history[-1]["loss"]).all()
    policy = Policy(method, jax.vmap(method.policy_params)(result.state), (0,))
    policy.save(tmp_path / "policy")
    loaded = Policy.load(tmp_path / "policy")
    assert np.array_equal(loaded.act(demos.obs[:8]), policy.act(demos.obs[:8]))
