"""A validated table's rows grouped by stay (hours checked to increase within each stay), its
covariates forward-filled within each stay, its sites split into training and test, and its stay ids
as episode ids."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from icil.data.tabular.validation import INT32, ROWS_NOTE, CheckedTable, listed_rows
from icil.errors import IcilError

_FLOAT32_MAX = float(np.finfo(np.float32).max)


_INTEGER = re.compile(r"^\s*[+-]?\d+\s*$")


@dataclass(frozen=True)
class StayGroups:
    """The table's rows grouped by stay: ``order`` lists the table rows by site, then stay (each in order
    of first appearance), then table order. ``site_codes``/``stay_codes`` are per table row."""

    order: np.ndarray
    site_codes: np.ndarray
    site_names: tuple[str, ...]
    stay_codes: np.ndarray
    stays_with_gaps: int

    @property
    def sorted_sites(self) -> np.ndarray:
        return self.site_codes[self.order]

    @property
    def sorted_stays(self) -> np.ndarray:
        return self.stay_codes[self.order]

    @property
    def longest_stay(self) -> int:
        return int(np.bincount(self.stay_codes).max())


def group_stays(table: CheckedTable) -> StayGroups:
    """Rows grouped by stay, hours checked to increase within each stay, hour gaps counted."""
    site_codes, site_names = pd.factorize(table.sites, sort=False)
    stay_codes, _ = pd.factorize(pd.Series(site_codes).astype(str) + "\x1f" + table.stays, sort=False)
    order = np.lexsort((np.arange(len(site_codes)), stay_codes, site_codes))
    stay_sorted, hour_sorted = stay_codes[order], table.hours[order]
    same = stay_sorted[1:] == stay_sorted[:-1]
    step = np.diff(hour_sorted)
    rows, hour = table.row_numbers, table.columns.hour
    duplicate = same & (step == 0)
    if duplicate.any():
        where = np.flatnonzero(duplicate)
        pairs = np.unique(np.r_[order[where], order[where + 1]])
        raise IcilError(
            f"{table.name}: column '{hour}': duplicate hours within a stay in rows {listed_rows(rows[pairs])} "
            f"({ROWS_NOTE}); each stay needs one row per hour"
        )
    unsorted = same & (step < 0)
    if unsorted.any():
        where = np.flatnonzero(unsorted) + 1
        raise IcilError(
            f"{table.name}: column '{hour}': hours go backwards within a stay in rows "
            f"{listed_rows(rows[order[where]])} ({ROWS_NOTE}); sort each stay by hour"
        )
    positive = step[same & (step > 0)]
    gaps = same & (step > (positive.min() if len(positive) else 0))
    return StayGroups(
        order=order,
        site_codes=site_codes,
        site_names=tuple(str(s) for s in site_names),
        stay_codes=stay_codes,
        stays_with_gaps=len(np.unique(stay_sorted[1:][gaps])),
    )


def fill_covariates(table: CheckedTable, groups: StayGroups) -> tuple[pd.DataFrame, dict[str, int]]:
    """The covariates in stay order, forward-filled within each stay, and the cells filled per column.
    A value still missing (before a stay's first measurement) or infinite is an ``IcilError``."""
    features = pd.DataFrame({c: table.values[c][groups.order] for c in table.values})
    before = features.isna().sum()
    features = features.groupby(groups.sorted_stays, sort=False).ffill()
    forward_filled = {c: int(before[c] - features[c].isna().sum()) for c in table.values}
    rows = table.row_numbers[groups.order]
    for column in table.values:
        still = features[column].isna().to_numpy()
        if still.any():
            raise IcilError(
                f"{table.name}: column '{column}': missing values left after forward fill within each stay "
                f"in rows {listed_rows(np.sort(rows[still]))} ({ROWS_NOTE}); these stays have no earlier value to "
                "carry forward: impute them before loading"
            )
        # Observations are float32: a larger value would become inf.
        infinite = ~(np.abs(features[column].to_numpy()) <= _FLOAT32_MAX)
        if infinite.any():
            raise IcilError(
                f"{table.name}: column '{column}': infinite values (or beyond the float32 range) in rows "
                f"{listed_rows(np.sort(rows[infinite]))} ({ROWS_NOTE})"
            )
    return features, forward_filled


def split_sites(
    site_names: Sequence[str], test_site: str | None, name: str, site_column: str
) -> tuple[tuple[str, ...], str | None]:
    """The training sites (in order of first appearance) and the test site, at least two training sites."""
    if test_site is not None and str(test_site) not in site_names:
        raise IcilError(
            f"{name}: column '{site_column}': test site '{test_site}' is not in the table; sites are {list(site_names)}"
        )
    test_name = None if test_site is None else str(test_site)
    train_sites = tuple(s for s in site_names if s != test_name)
    if len(train_sites) < 2:
        raise IcilError(
            f"{name}: column '{site_column}': ICIL needs at least two training sites, found {list(train_sites)}"
            + (f" besides test site '{test_name}'" if test_name else "")
        )
    return train_sites, test_name


def stay_episode_ids(
    stays: np.ndarray, site_codes: np.ndarray, stay_codes: np.ndarray
) -> tuple[np.ndarray, bool]:
    """Stay ids as int32 episode ids when they are all integers, else per-site appearance order."""
    if all(_INTEGER.match(s) for s in stays):
        values = [int(s) for s in stays]  # compared as Python ints: an id past int64 must not overflow
        if min(values) >= INT32.min and max(values) <= INT32.max:
            return np.array(values, dtype=np.int32), False
    ids = np.empty(len(stays), dtype=np.int32)
    for site in np.unique(site_codes):
        mask = site_codes == site
        ids[mask] = pd.factorize(stay_codes[mask], sort=False)[0]
    return ids, True
