"""Training checkpoints: a ``fit`` that is stopped resumes from its last saved chunk.

A checkpoint folder holds ``arrays.npz`` (every group's state and PRNG keys, leaf by leaf) and
``progress.json`` (written last: the phase and step reached, the history so far, the seconds
spent, the SHA-256 of ``arrays.npz`` and a fingerprint of what was being trained). Chunks are
compiled programs of fixed lengths, so a resumed fit computes exactly the updates an unstopped one
would: the same numbers, to the bit, on the same machine. A checkpoint of other training (another
method, config, seeds or data) or one that does not read back is ignored, and the fit starts over.
Arrays are read with ``allow_pickle=False``: a checkpoint never runs code.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from icil.io import atomic_write

ARRAYS_FILE = "arrays.npz"
PROGRESS_FILE = "progress.json"
CHECKPOINT_EVERY_S = 600.0
"""Seconds of training between saves: a stop loses at most this much (plus one chunk)."""


@dataclass(frozen=True)
class Resumed:
    """Where a checkpoint left off: ``steps_done`` updates into phase ``phase_index``."""

    phase_index: int
    steps_done: int
    groups: list[tuple[Any, jax.Array]]
    """Each group's (state, keys), in group order, as numpy arrays in the groups' pytree structure."""
    history: list[dict[str, Any]]
    seconds: dict[str, float]


def fingerprint(method: Any, seeds: Sequence[int], chunk_steps: int, data: Any) -> str:
    """What a checkpoint was trained on: the method and its config, the seeds, the chunk length and
    a digest of every array of the stacked data."""
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(data):
        array = np.asarray(leaf)
        digest.update(f"{array.dtype}{array.shape}".encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    described = {
        "method": method.name,
        "config": method.config.to_dict(),
        "spec": repr(method.spec),
        "seeds": list(seeds),
        "chunk_steps": chunk_steps,
        "data": digest.hexdigest(),
    }
    return hashlib.sha256(json.dumps(described, sort_keys=True, default=str).encode()).hexdigest()


def saved_progress(folder: Path) -> tuple[int, int] | None:
    """(phase index, updates done in it) of the checkpoint in ``folder``; None where there is none
    or it does not read (what ``icil reproduce --plan`` says a stopped cell resumes from)."""
    try:
        progress = json.loads((Path(folder) / PROGRESS_FILE).read_text())
        return int(progress["phase_index"]), int(progress["steps_done"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


class TrainingCheckpoint:
    """The checkpoint of one ``fit`` in ``folder`` (a folder of its own)."""

    def __init__(
        self,
        folder: Path,
        every_s: float = CHECKPOINT_EVERY_S,
        on_resume: Callable[[Resumed], None] | None = None,
    ) -> None:
        """``on_resume`` is told where a fit resumes (to say so, say) before it trains on."""
        self.folder = Path(folder)
        self.every_s = every_s
        self.on_resume = on_resume
        self.fingerprint = ""
        self._last_save = time.monotonic()

    def start(self, fingerprint: str) -> None:
        """Bind to the training being started; the save clock starts now."""
        self.fingerprint = fingerprint
        self._last_save = time.monotonic()

    def due(self) -> bool:
        return time.monotonic() - self._last_save >= self.every_s

    def save(
        self,
        phase_index: int,
        steps_done: int,
        groups: Sequence[tuple[Any, jax.Array]],
        history: list[dict[str, Any]],
        seconds: dict[str, float],
    ) -> None:
        """Keep the groups' (state, keys) after ``steps_done`` updates of phase ``phase_index``."""
        leaves = jax.tree.leaves(list(groups))
        buffer = io.BytesIO()
        np.savez(buffer, **{f"leaf_{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)})
        arrays = buffer.getvalue()
        atomic_write(self.folder / ARRAYS_FILE, arrays)
        progress = {
            "fingerprint": self.fingerprint,
            "arrays_sha256": hashlib.sha256(arrays).hexdigest(),
            "n_leaves": len(leaves),
            "phase_index": phase_index,
            "steps_done": steps_done,
            "history": history,
            "seconds": seconds,
        }
        # Python's json writes and reads NaN, so a history is restored as it was
        atomic_write(self.folder / PROGRESS_FILE, (json.dumps(progress) + "\n").encode())
        self._last_save = time.monotonic()

    def load(self, like: Sequence[tuple[Any, jax.Array]]) -> Resumed | None:
        """The saved progress, shaped as ``like`` (freshly initialised groups); None where there is
        none, or where it is of other training or does not read back (the fit then starts over)."""
        try:
            progress = json.loads((self.folder / PROGRESS_FILE).read_text())
            if progress["fingerprint"] != self.fingerprint:
                return None
            arrays = (self.folder / ARRAYS_FILE).read_bytes()
            if hashlib.sha256(arrays).hexdigest() != progress["arrays_sha256"]:
                return None
            template, structure = jax.tree.flatten(list(like))
            with np.load(io.BytesIO(arrays), allow_pickle=False) as saved:
                leaves = [saved[f"leaf_{i}"] for i in range(progress["n_leaves"])]
            if len(leaves) != len(template) or any(
                leaf.shape != t.shape or leaf.dtype != t.dtype  # no copy of the template to the host
                for leaf, t in zip(leaves, template, strict=True)
            ):
                return None
            resumed = Resumed(
                phase_index=int(progress["phase_index"]),
                steps_done=int(progress["steps_done"]),
                groups=[tuple(g) for g in jax.tree.unflatten(structure, leaves)],
                history=list(progress["history"]),
                seconds={k: float(v) for k, v in progress["seconds"].items()},
            )
        except (OSError, ValueError, KeyError, TypeError):
            return None
        if self.on_resume is not None:
            self.on_resume(resumed)
        return resumed

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)
