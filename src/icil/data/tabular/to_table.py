"""``transitions_to_table``: cohorts written out as a long table that ``transitions_from_table`` reads
back into identical ``Transitions``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from icil.data.tabular.files import write_table
from icil.data.tabular.history import history_observations
from icil.data.transitions import Transitions
from icil.errors import IcilError


def transitions_to_table(
    parts: Transitions | Sequence[Transitions],
    path: str | Path | None = None,
    *,
    history: int = 4,
    covariate_names: Sequence[str] | None = None,
    current_names: Sequence[str] | None = None,
    site_column: str = "site",
    stay_column: str = "stay_id",
    hour_column: str = "hour",
    action_column: str = "action",
) -> pd.DataFrame:
    """Cohorts as a long table that :func:`transitions_from_table` reads back into identical
    ``Transitions`` (same env names, order, ids, observations).

    Each transition becomes one row: its site (env name), stay (episode id), hour (timestep), action,
    the current hour's covariates (the newest frame of ``obs``) and the current-only features. The
    split of ``obs`` is given by ``covariate_names`` (C per-hour covariates; the remaining
    ``obs_dim - history * C`` are current-only) or by ``current_names`` (K current-only); with neither,
    all features are per-hour. Transitions not built with this history construction are refused, as
    they would not round-trip. Writes CSV or Parquet when ``path`` is given (by suffix).
    """
    parts = [parts] if isinstance(parts, Transitions) else list(parts)
    if not parts:
        raise IcilError("transitions_to_table needs at least one Transitions")
    obs_dim = parts[0].obs_dim
    if covariate_names is not None:
        n_cov = len(covariate_names)
        n_cur = obs_dim - history * n_cov
    elif current_names is not None:
        n_cur = len(current_names)
        n_cov = (obs_dim - n_cur) // history
    else:
        n_cur, n_cov = 0, obs_dim // history
    if n_cur < 0 or history * n_cov + n_cur != obs_dim:
        raise IcilError(
            f"observations have {obs_dim} features, not {history} hours x {n_cov} covariates + {n_cur} current-only"
        )
    covariate_names = list(covariate_names or [f"x{j:03d}" for j in range(n_cov)])
    current_names = list(current_names or [f"c{j:03d}" for j in range(n_cur)])
    if len(current_names) != n_cur:
        raise IcilError(f"got {len(current_names)} current-only names for {n_cur} current-only features")
    tables = []
    seen: set[str] = set()
    for part in parts:
        if part.obs_dim != obs_dim:
            raise IcilError(f"{part.source}: {part.obs_dim} features, the first part has {obs_dim}")
        clash = seen & set(part.env_names)
        if clash:
            raise IcilError(f"{part.source}: sites {sorted(clash)} appear in two parts")
        seen |= set(part.env_names)
        _check_layout(part, history, n_cov, n_cur)
        newest = part.obs[:, (history - 1) * n_cov : history * n_cov]
        table = pd.DataFrame(
            {
                site_column: np.asarray(part.env_names, dtype=object)[part.env_ids],
                stay_column: part.episode_ids.astype(np.int64),
                hour_column: part.timesteps.astype(np.int64),
                action_column: part.actions.astype(np.int64),
            }
        )
        data = np.concatenate([newest, part.obs[:, history * n_cov :]], axis=1).astype(np.float64)
        table = pd.concat([table, pd.DataFrame(data, columns=covariate_names + current_names)], axis=1)
        tables.append(table)
    table = pd.concat(tables, ignore_index=True)
    if path is not None:
        # Every value is a float32 (obs is float32): 9 significant digits write it exactly.
        write_table(table, path, float_format="%.9g")
    return table


def _check_layout(part: Transitions, history: int, n_cov: int, n_cur: int) -> None:
    """Refuse transitions whose observations are not the history construction of their own rows."""
    key = part.env_ids.astype(np.int64) * (int(part.episode_ids.max(initial=0)) + 1) + part.episode_ids
    starts = np.r_[True, key[1:] != key[:-1]]
    if len(np.unique(key)) != starts.sum():
        raise IcilError(f"{part.source}: the rows of each stay must be contiguous to write a table")
    lengths = np.diff(np.r_[np.flatnonzero(starts), len(part)])
    newest = part.obs[:, (history - 1) * n_cov : history * n_cov]
    obs, next_obs, terminated, timesteps = history_observations(
        newest, part.obs[:, history * n_cov :], lengths, history
    )
    for field_name, rebuilt in (
        ("obs", obs),
        ("next_obs", next_obs),
        ("terminated", terminated),
        ("timesteps", timesteps),
    ):
        if not np.array_equal(getattr(part, field_name), rebuilt):
            raise IcilError(
                f"{part.source}: field '{field_name}' is not the {history}-hour history construction of "
                "the rows (stays in hour order from 0, zeros before admission, a terminal last row); "
                "the table would not read back identically"
            )
