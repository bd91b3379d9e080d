"""Training curves: history.csv of `icil train`, curves/<hash>.csv of a sweep cell, the
learning-curve figure of `icil report`, TensorBoard scalars, and an engine whose numbers the
hooks that record them do not change."""

from __future__ import annotations

import json
import shutil
import struct
import sys
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from grids import tiny_grid_toml
from icil.cli import app
from icil.data.store import load_dataset
from icil.engine.training import fit
from icil.errors import IcilError
from icil.experiments.report.curves import CurveRecorder, history_frame
from icil.experiments.report.figures import report_directory
from icil.experiments.run.runner import run_grid
from icil.experiments.spec.grid import load_grid
from icil.methods import build_method
from icil.methods.method import DataSpec
from icil.suites.collect import collect_to_dir

STEPS = 1000  # two chunks of `icil train` (500 updates each)
BC_COLUMNS = ["phase", "step", "run", "seed", "accuracy", "loss"]
HELDOUT_COLUMNS = ["val_loglik", "heldout_accuracy", "train_accuracy"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, cartpole_suite) -> Path:
    """Two expert trajectories from each CartPole training environment, as `icil collect` writes them."""
    return collect_to_dir(cartpole_suite, 2, 0, tmp_path_factory.mktemp("data") / "cartpole")


def train(dataset: Path, out: Path, *options: str) -> pd.DataFrame:
    command = ["train", "--method", "bc", "--data", str(dataset), "--out", str(out), "--seeds", "3,8"]
    result = CliRunner().invoke(app, [*command, "--steps", str(STEPS), *options])
    assert result.exit_code == 0, result.output
    return pd.read_csv(out / "history.csv")


def test_icil_train_writes_one_row_per_chunk_and_run(dataset, tmp_path):
    history = train(dataset, tmp_path / "policy")
    assert list(history.columns) == BC_COLUMNS
    assert list(zip(history["step"], history["run"], history["seed"], strict=True)) == [
        (500, 0, 3),
        (500, 1, 8),
        (1000, 0, 3),
        (1000, 1, 8),
    ]
    assert set(history["phase"]) == {"policy"}
    assert np.isfinite(history[["accuracy", "loss"]].to_numpy()).all()
    assert (tmp_path / "policy" / "policy.json").is_file()


def test_icil_train_with_a_holdout_scores_it_per_chunk(dataset, tmp_path):
    history = train(dataset, tmp_path / "policy", "--holdout", "0.5")
    assert list(history.columns) == BC_COLUMNS + HELDOUT_COLUMNS
    assert len(history) == 4 and np.isfinite(history[HELDOUT_COLUMNS].to_numpy()).all()
    assert history["heldout_accuracy"].between(0, 1).all() and (history["val_loglik"] < 0).all()
    info = json.loads((tmp_path / "policy" / "policy.json").read_text())["info"]
    assert info["holdout"]["fraction"] == 0.5
    assert min(info["holdout"]["heldout_transitions_per_env"]) > 0  # one of two trajectories per env


def test_a_stopped_icil_train_resumes_from_its_checkpoint_to_the_same_policy(dataset, tmp_path):
    from icil.engine.checkpoint import TrainingCheckpoint
    from icil.policy.trained import Policy

    whole = train(dataset, tmp_path / "whole")
    data = load_dataset(dataset).transitions
    learner = build_method("bc", DataSpec.of(data), {"steps": STEPS})

    def stop(phase: str, done: int, total: int, metrics: dict) -> None:
        raise KeyboardInterrupt  # the user's Ctrl-C after the first chunk, once it is saved

    checkpoint = TrainingCheckpoint(tmp_path / "resumed" / "training", every_s=0.0)
    with pytest.raises(KeyboardInterrupt):
        fit(learner, [data], [3, 8], chunk_steps=500, on_chunk=stop, checkpoint=checkpoint)
    command = ["train", "--method", "bc", "--data", str(dataset), "--out", str(tmp_path / "resumed")]
    result = CliRunner().invoke(app, [*command, "--seeds", "3,8", "--steps", str(STEPS)])
    assert result.exit_code == 0, result.output
    assert "resuming the stopped training" in result.output and "from update 500" in result.output
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "resumed" / "history.csv"), whole)
    before, after = Policy.load(tmp_path / "whole"), Policy.load(tmp_path / "resumed")
    for a, b in zip(jax.tree.leaves(before.params), jax.tree.leaves(after.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not (tmp_path / "resumed" / "training").exists()  # gone once the policy is saved


def test_icil_train_refuses_a_holdout_that_is_not_a_fraction(dataset, tmp_path):
    result = CliRunner().invoke(
        app,
        ["train", "--method", "bc", "--data", str(dataset), "--out", str(tmp_path / "p"), "--holdout", "1.5"],
    )
    assert isinstance(result.exception, IcilError) and "--holdout" in str(result.exception)
    assert not (tmp_path / "p").exists()


def read_scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """The scalars of the TensorBoard event files in ``folder``: per tag, (step, value) pairs."""
    from tensorboardX.proto import event_pb2

    scalars: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data, at = path.read_bytes(), 0
        while at < len(data):  # TFRecord: length (8 bytes), its CRC (4), the record, its CRC (4)
            (length,) = struct.unpack("<Q", data[at : at + 8])
            event = event_pb2.Event.FromString(data[at + 12 : at + 12 + length])
            at += 16 + length
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


def test_tensorboard_scalars_match_the_history(dataset, tmp_path):
    pytest.importorskip("tensorboardX")
    history = train(dataset, tmp_path / "policy", "--holdout", "0.5", "--tensorboard", str(tmp_path / "tb"))
    assert sorted(p.name for p in (tmp_path / "tb").iterdir()) == ["seed3", "seed8"]
    for seed, rows in history.groupby("seed"):
        scalars = read_scalars(tmp_path / "tb" / f"seed{seed}")
        assert set(scalars) == {f"policy/{name}" for name in BC_COLUMNS[4:] + HELDOUT_COLUMNS}
        for name, logged in scalars.items():
            expected = rows[name.removeprefix("policy/")].to_numpy()
            assert [step for step, _ in logged] == rows["step"].tolist()
            np.testing.assert_allclose([value for _, value in logged], expected, rtol=1e-6)


def test_tensorboard_without_its_extra_names_the_extra(cartpole_data, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # what an environment without it imports
    learner = build_method("bc", DataSpec.of(cartpole_data), {"steps": 10})
    with pytest.raises(IcilError, match=r"icil\[tensorboard\]"):
        CurveRecorder(learner, [0], tensorboard=tmp_path / "tb")
    assert not (tmp_path / "tb").exists()


# --------------------------------------------------------------------------- sweeps and the report

SELECTION = """
[selection]
n_configs = 2
holdout = 0.5

[selection.space.bc]
learning_rate = { log_uniform = [1e-4, 1e-2] }
"""


def sweep(tmp_path: Path, experiment: str, toml: str) -> Path:
    path = tmp_path / f"{experiment}.toml"
    path.write_text(toml)
    (table,) = run_grid(load_grid(experiment, file=path), tmp_path / "out")
    return table


@pytest.fixture(scope="module")
def figure3_table(tmp_path_factory) -> Path:
    """A tiny figure3 sweep: BC, N = 1, two runs, two chunks of 1000 updates."""
    return sweep(tmp_path_factory.mktemp("figure3"), "figure3", tiny_grid_toml(runs=2, steps=2000))


def test_a_sweep_cell_writes_its_curves_and_the_report_draws_them(figure3_table, tmp_path):
    out = shutil.copytree(figure3_table.parents[2], tmp_path / "out")
    table = out / "figure3" / "cartpole" / "results.csv"
    (config_hash,) = set(pd.read_csv(table, dtype={"config_hash": str})["config_hash"])
    curves = pd.read_csv(table.parent / "curves" / f"{config_hash}.csv")
    assert list(curves.columns) == ["config_id", "selected", "phase", "step", "run", "accuracy", "loss"]
    assert list(zip(curves["step"], curves["run"], strict=True)) == [
        (1000, 0),
        (1000, 1),
        (2000, 0),
        (2000, 1),
    ]
    assert curves["selected"].all() and set(curves["config_id"]) == {-1}
    assert np.isfinite(curves[["accuracy", "loss"]].to_numpy()).all()
    fits = json.loads((table.parent / "curves" / f"{config_hash}.json").read_text())["fits"]
    assert curves["loss"].tolist() == [fits[0]["history"][c]["loss"][r] for c in (0, 1) for r in (0, 1)]

    written = report_directory(out)
    figure = table.parent / "learning_curves_cartpole_N1_k3.png"
    assert figure in written and figure.stat().st_size > 10_000
    assert figure.name in (table.parent / "report.md").read_text()


def test_the_report_skips_learning_curves_of_a_table_without_them(figure3_table, tmp_path):
    out = shutil.copytree(figure3_table.parents[2], tmp_path / "out")
    shutil.rmtree(out / "figure3" / "cartpole" / "curves")  # a table from before the curves were kept
    written = report_directory(out)
    assert written and not [p for p in written if p.name.startswith("learning_curves")]
    assert "Learning curves" not in (out / "figure3" / "cartpole" / "report.md").read_text()


def test_a_selection_cell_marks_each_runs_selected_config(tmp_path):
    toml = tiny_grid_toml("figure3-selected", runs=2, steps=40, eval_envs=["test"]) + SELECTION
    table = sweep(tmp_path, "figure3-selected", toml)
    search = pd.read_csv(table.with_name("search.csv"), dtype={"config_hash": str})
    curves = pd.read_csv(table.parent / "curves" / f"{search['config_hash'][0]}.csv")
    assert len(curves) == 4 and set(HELDOUT_COLUMNS) <= set(curves.columns)  # 2 configs x 1 chunk x 2 runs
    merged = curves.merge(search, on=["config_id", "run"], suffixes=("", "_search"))
    assert (merged["selected"] == merged["selected_search"]).all()
    np.testing.assert_allclose(merged["val_loglik"], merged["val_loglik_search"])
    report_directory(tmp_path / "out")
    assert (table.parent / "learning_curves_cartpole_N1_k3.png").stat().st_size > 10_000


# --------------------------------------------------------------------------- the engine


def test_recording_curves_leaves_the_engines_numbers_unchanged(dataset):
    """The hooks change no number, and see every chunk of every run as it ends. (The shapes of
    `icil train` above, so its compiled programs are reused.)"""
    data = load_dataset(dataset).transitions
    learner = build_method("bc", DataSpec.of(data), {"steps": STEPS})
    seeds = [0, 1]
    plain = fit(learner, [data], seeds, chunk_steps=500)
    seen = []
    with CurveRecorder(learner, seeds, (data, data)) as recorder:
        hooked = fit(
            learner, [data], seeds, chunk_steps=500, on_state=recorder.on_state, on_history=seen.append
        )
    for a, b in zip(jax.tree.leaves(plain.state), jax.tree.leaves(hooked.state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert hooked.history == seen  # with the held-out scores on_state returned
    assert [{name: e[name] for name in p} for p, e in zip(plain.history, hooked.history, strict=True)] == (
        plain.history
    )
    frame = history_frame(hooked.history, seeds)
    assert len(frame) == 2 * 2 and list(frame.columns) == BC_COLUMNS + HELDOUT_COLUMNS
    np.testing.assert_array_equal(frame["heldout_accuracy"], frame["train_accuracy"])  # the same split
