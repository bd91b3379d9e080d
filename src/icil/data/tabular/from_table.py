"""``transitions_from_table``: a long table of stays read, validated and built into the ``Transitions``
of its training sites and of its test site, with a ``TableSummary``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from icil.data.tabular.files import read_table
from icil.data.tabular.history import history_observations
from icil.data.tabular.stays import StayGroups, fill_covariates, group_stays, split_sites, stay_episode_ids
from icil.data.tabular.summary import TableSummary
from icil.data.tabular.validation import (
    CheckedTable,
    TableColumns,
    check_history,
    select_columns,
    validate_table,
)
from icil.data.transitions import Transitions
from icil.errors import IcilError


def transitions_from_table(
    source: str | Path | pd.DataFrame,
    *,
    site_column: str = "site",
    stay_column: str = "stay_id",
    hour_column: str = "hour",
    action_column: str = "action",
    covariates: Sequence[str] | None = None,
    covariate_prefix: str | None = None,
    current_covariates: Sequence[str] | None = None,
    current_prefix: str | None = None,
    history: int = 4,
    test_site: str | None = None,
    n_actions: int | None = None,
) -> tuple[Transitions, Transitions | None, TableSummary]:
    """Validated training ``Transitions`` (all sites but ``test_site``, env ids in order of first
    appearance), the test site's ``Transitions`` (or ``None``) and a ``TableSummary``.

    Give the per-hour covariates as a list (``covariates``) or by name prefix (``covariate_prefix``);
    likewise, optionally, the current-only covariates. ``n_actions`` defaults to the largest action + 1
    (at least 2). ICIL needs at least two training sites. A stay shorter than ``history`` is padded with
    zeros before admission; a ``history`` longer than every stay of the table is refused (its oldest
    hours would be zeros in every row).
    """
    frame, name = read_table(source)
    check_history(history)
    keys = (site_column, stay_column, hour_column, action_column)
    if len(set(keys)) != len(keys):
        raise IcilError(f"site, stay, hour and action columns must differ, got {list(keys)}")
    per_hour = select_columns(frame, name, covariates, covariate_prefix, "covariates", required=True)
    current = select_columns(
        frame, name, current_covariates, current_prefix, "current_covariates", required=False
    )
    columns = TableColumns(*keys, per_hour=tuple(per_hour), current=tuple(current))
    table = validate_table(frame, name, columns, n_actions)
    groups = group_stays(table)
    if history > groups.longest_stay:
        raise IcilError(
            f"history {history} is longer than the longest stay in {name} ({groups.longest_stay} rows): the "
            f"oldest hours would be zeros in every row; use --history {groups.longest_stay} or less"
        )
    features, forward_filled = fill_covariates(table, groups)
    train_sites, test_name = split_sites(groups.site_names, test_site, name, site_column)
    inferred = n_actions is None
    n_actions = max(2, int(table.actions.max()) + 1) if n_actions is None else int(n_actions)
    episode_ids, renumbered = stay_episode_ids(
        table.stays.to_numpy()[groups.order], groups.sorted_sites, groups.sorted_stays
    )

    def build(sites: tuple[str, ...]) -> Transitions:
        return build_observations(table, groups, features, episode_ids, sites, history, n_actions)

    train = build(train_sites)
    test = build((test_name,)) if test_name is not None else None
    sites = (train_sites, test_name)
    summary = _summary(table, groups, sites, history, n_actions, inferred, forward_filled, renumbered)
    return train, test, summary


def _summary(
    table: CheckedTable,
    groups: StayGroups,
    sites: tuple[tuple[str, ...], str | None],
    history: int,
    n_actions: int,
    inferred: bool,
    forward_filled: dict[str, int],
    renumbered: bool,
) -> TableSummary:
    """What was read and built: rows, stays and action counts per site (every row is counted)."""
    per_site = {s: groups.site_codes == i for i, s in enumerate(groups.site_names)}
    return TableSummary(
        source=table.name,
        n_rows=len(table.hours),
        history=int(history),
        covariates=table.columns.per_hour,
        current_covariates=table.columns.current,
        n_actions=n_actions,
        n_actions_inferred=inferred,
        train_sites=sites[0],
        test_site=sites[1],
        stays={s: len(np.unique(groups.stay_codes[rows])) for s, rows in per_site.items()},
        rows={s: int(rows.sum()) for s, rows in per_site.items()},
        action_counts={
            s: np.bincount(table.actions[rows], minlength=n_actions).tolist() for s, rows in per_site.items()
        },
        forward_filled=forward_filled,
        stays_with_hour_gaps=groups.stays_with_gaps,
        renumbered_stays=renumbered,
    )


def build_observations(
    table: CheckedTable,
    groups: StayGroups,
    features: pd.DataFrame,
    episode_ids: np.ndarray,
    sites: tuple[str, ...],
    history: int,
    n_actions: int,
) -> Transitions:
    """The ``Transitions`` of ``sites`` (env ids in that order): history observations of each stay."""
    codes = [groups.site_names.index(s) for s in sites]
    mask = np.isin(groups.sorted_sites, codes)
    in_stays = groups.sorted_stays[mask]
    starts = np.flatnonzero(np.r_[True, in_stays[1:] != in_stays[:-1]])
    lengths = np.diff(np.r_[starts, len(in_stays)])
    frames = features[list(table.columns.per_hour)].to_numpy(np.float64)[mask]
    extras = features[list(table.columns.current)].to_numpy(np.float64)[mask]
    obs, next_obs, terminated, timesteps = history_observations(frames, extras, lengths, history)
    env_of_code = np.full(len(groups.site_names), -1)
    env_of_code[codes] = np.arange(len(codes))
    return Transitions(
        obs=obs,
        actions=table.actions[groups.order][mask],
        next_obs=next_obs,
        terminated=terminated,
        env_ids=env_of_code[groups.sorted_sites[mask]],
        episode_ids=episode_ids[mask],
        timesteps=timesteps,
        env_names=sites,
        n_actions=n_actions,
        source=table.name,
    )
