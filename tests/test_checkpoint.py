"""Training checkpoints: a fit stopped between chunks resumes from its last save, to the bit.
(The resumption past the end of a phase, ICIL's energy phase, is in ``tests/test_icil.py``.)"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from icil.engine.checkpoint import ARRAYS_FILE, PROGRESS_FILE, TrainingCheckpoint
from icil.engine.training import fit
from icil.methods import build_method
from icil.methods.method import DataSpec

STEPS, CHUNK = 90, 30
SEEDS = list(range(7))  # two programs of five runs, the second padded: each group is saved and restored


class Stopped(Exception):
    """Stands for a sweep killed between two chunks."""


def stop_at(step: int, stop: type[BaseException] = Stopped):
    def on_chunk(phase: str, done: int, total: int, metrics: dict[str, float]) -> None:
        if done == step:
            raise stop

    return on_chunk


def probe(phase: str, step: int, state) -> dict[str, list[float]]:
    """A score per run that depends on the state, as the held-out scores of a selection do."""
    first = np.asarray(jax.tree.leaves(state)[0])
    return {"probe": [float(first[run].sum()) for run in range(len(first))]}


def bc_fit(bc, data, checkpoint: TrainingCheckpoint | None = None, seeds=SEEDS, on_chunk=None):
    return fit(bc, [data], seeds, chunk_steps=CHUNK, on_chunk=on_chunk, on_state=probe, checkpoint=checkpoint)


def assert_same_fit(a, b) -> None:
    for x, y in zip(jax.tree.leaves(a.state), jax.tree.leaves(b.state), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert a.history == b.history


@pytest.fixture(scope="module")
def bc(cartpole_data):
    return build_method("bc", DataSpec.of(cartpole_data), {"steps": STEPS})


@pytest.fixture(scope="module")
def whole(bc, cartpole_data):
    return bc_fit(bc, cartpole_data)


def test_a_fit_stopped_between_chunks_resumes_to_the_same_numbers(bc, cartpole_data, whole, tmp_path):
    with pytest.raises(Stopped):  # saved after every chunk
        bc_fit(bc, cartpole_data, TrainingCheckpoint(tmp_path, every_s=0.0), on_chunk=stop_at(2 * CHUNK))
    progress = json.loads((tmp_path / PROGRESS_FILE).read_text())
    assert (progress["phase_index"], progress["steps_done"]) == (0, 2 * CHUNK)  # saved before the stop
    seen = []
    resumed = bc_fit(
        bc,
        cartpole_data,
        TrainingCheckpoint(tmp_path),
        on_chunk=lambda phase, done, total, metrics: seen.append(done),
    )
    assert seen == [3 * CHUNK]  # only the chunk after the save
    assert_same_fit(resumed, whole)  # the restored history keeps the probe's scores too
    assert "probe" in resumed.history[0] and len(jax.tree.leaves(resumed.state)[0]) == len(SEEDS)


def test_a_checkpoint_of_other_training_or_one_that_does_not_read_back_is_ignored(
    bc, cartpole_data, whole, tmp_path
):
    with pytest.raises(Stopped):
        bc_fit(bc, cartpole_data, TrainingCheckpoint(tmp_path, every_s=0.0), on_chunk=stop_at(CHUNK))
    other_seeds = [seed + 1 for seed in SEEDS]
    again = bc_fit(bc, cartpole_data, TrainingCheckpoint(tmp_path, every_s=3600.0), seeds=other_seeds)
    assert_same_fit(again, bc_fit(bc, cartpole_data, seeds=other_seeds))  # trained from the first update
    # the end of a phase is saved even when the clock is not due; now spoil the arrays
    assert json.loads((tmp_path / PROGRESS_FILE).read_text())["steps_done"] == STEPS
    (tmp_path / ARRAYS_FILE).write_bytes(b"not an npz")
    assert_same_fit(bc_fit(bc, cartpole_data, TrainingCheckpoint(tmp_path)), whole)


@pytest.mark.parametrize("stop", [KeyboardInterrupt, SystemExit])  # Ctrl-C; SIGTERM in the CLI and workers
def test_a_stopped_fit_keeps_its_last_finished_chunk_though_no_save_was_due(
    bc, cartpole_data, whole, tmp_path, stop
):
    with pytest.raises(stop):
        bc_fit(
            bc, cartpole_data, TrainingCheckpoint(tmp_path, every_s=3600.0), on_chunk=stop_at(2 * CHUNK, stop)
        )
    progress = json.loads((tmp_path / PROGRESS_FILE).read_text())
    assert (progress["phase_index"], progress["steps_done"]) == (0, 2 * CHUNK)
    assert [entry["step"] for entry in progress["history"]] == [CHUNK, 2 * CHUNK]
    assert_same_fit(bc_fit(bc, cartpole_data, TrainingCheckpoint(tmp_path)), whole)
