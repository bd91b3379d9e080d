"""Training checkpoints: a fit stopped between chunks resumes from its last save, to the bit."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from icil.algorithms import build_method, fit
from icil.algorithms.base import DataSpec
from icil.algorithms.checkpoint import ARRAYS_FILE, PROGRESS_FILE, TrainingCheckpoint

# ICIL has two phases (the energy model's, then the policy's): a stop in the second resumes past the first
ICIL_FAST = {"steps": 120, "ebm_steps": 20, "ebm_chain_steps": 5, "ebm_buffer_size": 128}
CHUNK = 40


class Stopped(Exception):
    """Stands for a sweep killed between two chunks."""


def stop_at(phase_name: str, step: int):
    def on_chunk(phase: str, done: int, total: int, metrics: dict[str, float]) -> None:
        if (phase, done) == (phase_name, step):
            raise Stopped

    return on_chunk


def probe(phase: str, step: int, state) -> dict[str, list[float]] | None:
    """A score per run that depends on the state, as the held-out scores of a selection do."""
    if phase != "policy":
        return None
    leaves = jax.tree.leaves(state)
    return {"probe": [float(np.asarray(leaves[0])[run].sum()) for run in range(len(leaves[0]))]}


def assert_same_fit(a, b) -> None:
    for x, y in zip(jax.tree.leaves(a.state), jax.tree.leaves(b.state), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert a.history == b.history


@pytest.fixture(scope="module")
def icil_learner(cartpole_data):
    return build_method("icil", DataSpec.of(cartpole_data), ICIL_FAST)


@pytest.fixture(scope="module")
def whole(icil_learner, cartpole_data):
    return fit(icil_learner, [cartpole_data], [0, 1], chunk_steps=CHUNK, on_state=probe)


def icil_fit(learner, data, checkpoint: TrainingCheckpoint, seeds=(0, 1), on_chunk=None):
    """ICIL's fit with the probe's scores and a checkpoint; ``on_chunk`` may stop it."""
    return fit(
        learner,
        [data],
        list(seeds),
        chunk_steps=CHUNK,
        on_chunk=on_chunk,
        on_state=probe,
        checkpoint=checkpoint,
    )


def test_a_fit_stopped_in_its_second_phase_resumes_to_the_same_numbers(
    icil_learner, cartpole_data, whole, tmp_path
):
    folder = tmp_path / "training"
    with pytest.raises(Stopped):  # saved after every chunk
        icil_fit(
            icil_learner,
            cartpole_data,
            TrainingCheckpoint(folder, 0.0),
            on_chunk=stop_at("policy", 2 * CHUNK),
        )
    progress = json.loads((folder / PROGRESS_FILE).read_text())
    assert (progress["phase_index"], progress["steps_done"]) == (1, 2 * CHUNK)  # saved before the stop
    seen = []
    resumed = icil_fit(
        icil_learner,
        cartpole_data,
        TrainingCheckpoint(folder, 0.0),
        on_chunk=lambda phase, done, total, metrics: seen.append((phase, done)),
    )
    assert seen == [("policy", 3 * CHUNK)]  # only the chunk after the save
    assert_same_fit(resumed, whole)  # the restored history keeps the probe's scores too
    assert "probe" in resumed.history[-1] and "probe" not in resumed.history[0]  # policy chunks only
    assert set(resumed.seconds) == {"energy", "policy"}


def test_a_checkpoint_of_other_training_or_one_that_does_not_read_back_is_ignored(
    icil_learner, cartpole_data, whole, tmp_path
):
    folder = tmp_path / "training"
    with pytest.raises(Stopped):
        icil_fit(
            icil_learner, cartpole_data, TrainingCheckpoint(folder, 0.0), on_chunk=stop_at("policy", CHUNK)
        )
    assert (folder / ARRAYS_FILE).is_file()
    other_seeds = [0, 2]
    fresh = fit(icil_learner, [cartpole_data], other_seeds, chunk_steps=CHUNK, on_state=probe)
    again = icil_fit(icil_learner, cartpole_data, TrainingCheckpoint(folder, 3600.0), seeds=other_seeds)
    assert_same_fit(again, fresh)  # another training's save: trained from the first update
    # the end of each phase is saved even when the clock is not due; now spoil the arrays
    assert json.loads((folder / PROGRESS_FILE).read_text())["steps_done"] == ICIL_FAST["steps"]
    (folder / ARRAYS_FILE).write_bytes(b"not an npz")
    assert_same_fit(icil_fit(icil_learner, cartpole_data, TrainingCheckpoint(folder)), whole)


def test_runs_in_several_padded_groups_resume_to_the_same_numbers(cartpole_data, tmp_path):
    """Seven runs train as two programs of five (the second padded): each group is saved and restored."""
    bc = build_method("bc", DataSpec.of(cartpole_data), {"steps": 90})
    seeds = list(range(7))
    plain = fit(bc, [cartpole_data], seeds, chunk_steps=30)
    with pytest.raises(Stopped):
        fit(
            bc,
            [cartpole_data],
            seeds,
            chunk_steps=30,
            on_chunk=stop_at("policy", 60),
            checkpoint=TrainingCheckpoint(tmp_path / "training", every_s=0.0),
        )
    resumed = fit(
        bc, [cartpole_data], seeds, chunk_steps=30, checkpoint=TrainingCheckpoint(tmp_path / "training")
    )
    assert_same_fit(resumed, plain)
    assert len(jax.tree.leaves(resumed.state)[0]) == 7
