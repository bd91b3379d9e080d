"""The history observations of stays stored one after another: the per-hour covariates of the last
``history`` rows, oldest first, with zeros before admission, then the current-only covariates."""

from __future__ import annotations

import numpy as np

from icil.errors import IcilError


def history_observations(
    frames: np.ndarray, current: np.ndarray | None, lengths: np.ndarray, history: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """History observations for stays stored one after another.

    ``frames`` ``(N, C)`` are the per-hour covariates and ``current`` ``(N, K)`` the current-only ones,
    rows ordered by stay then hour; ``lengths`` ``(S,)`` are the stays' row counts (summing to N).
    Returns float32 ``obs`` and ``next_obs`` ``(N, history * C + K)``, ``terminated`` (the last row of
    each stay) and ``timesteps`` (position in the stay).
    """
    frames = np.asarray(frames, dtype=np.float32)
    n = len(frames)
    current = np.zeros((n, 0), np.float32) if current is None else np.asarray(current, dtype=np.float32)
    lengths = np.asarray(lengths, dtype=np.int64)
    if lengths.sum() != n or len(current) != n or (lengths < 1).any():
        raise IcilError(f"stay lengths sum to {lengths.sum()} with {n} frames; every stay needs a row")
    # One zero frame after each stay: the "hour" after discharge or death.
    extended = lengths + 1
    starts = np.r_[0, np.cumsum(extended)[:-1]]
    position = np.arange(extended.sum()) - np.repeat(starts, extended)
    real = position < np.repeat(lengths, extended)
    cov = np.zeros((len(position), frames.shape[1]), np.float32)
    cov[real] = frames
    cur = np.zeros((len(position), current.shape[1]), np.float32)
    cur[real] = current
    blocks = []
    for lag in range(history - 1, -1, -1):
        shifted = np.zeros_like(cov)
        if lag < len(cov):  # a window longer than all the rows stays zero
            shifted[lag:] = cov[: len(cov) - lag]
        shifted[position < lag] = 0.0
        blocks.append(shifted)
    window = np.concatenate([*blocks, cur], axis=1)
    rows = np.flatnonzero(real)
    timesteps = position[rows]
    terminated = timesteps == np.repeat(lengths, lengths) - 1
    return window[rows], window[rows + 1], terminated, timesteps
