"""Each column of a table checked for its role (site, stay, hour, action, covariates): a bad value is
an ``IcilError`` naming the column and the rows, numbered from 1 over the data rows."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from icil.data.store import MAX_ENV_NAME
from icil.errors import IcilError

ROWS_NOTE = "data rows numbered from 1, header excluded"


INT32 = np.iinfo(np.int32)


@dataclass(frozen=True)
class TableColumns:
    """Which columns of a table play which role."""

    site: str
    stay: str
    hour: str
    action: str
    per_hour: tuple[str, ...]
    current: tuple[str, ...]

    @property
    def covariates(self) -> tuple[str, ...]:
        return (*self.per_hour, *self.current)


@dataclass(frozen=True)
class CheckedTable:
    """A table's columns, each validated, in table order: site and stay labels as strings, hours,
    actions and covariates (still with missing values) as arrays."""

    name: str
    columns: TableColumns
    sites: pd.Series
    stays: pd.Series
    hours: np.ndarray
    actions: np.ndarray
    values: dict[str, np.ndarray]

    @property
    def row_numbers(self) -> np.ndarray:
        return np.arange(1, len(self.hours) + 1)


def check_history(history: Any) -> None:
    if isinstance(history, bool) or not isinstance(history, int | np.integer) or history < 1:
        raise IcilError(f"history must be a positive integer, got {history!r}")


def select_columns(
    frame: pd.DataFrame,
    name: str,
    columns: Sequence[str] | None,
    prefix: str | None,
    what: str,
    required: bool,
) -> list[str]:
    if columns is not None and prefix is not None:
        raise IcilError(f"give {what} as a list or as a prefix, not both")
    if columns is not None:
        if isinstance(columns, str):
            raise IcilError(f"{what} must be a list of column names, got the string '{columns}'")
        return [str(c) for c in columns]
    if prefix is not None:
        found = [str(c) for c in frame.columns if str(c).startswith(prefix)]
        if not found:
            raise IcilError(
                f"{name}: no column starts with '{prefix}' ({what}); columns: {list(frame.columns)[:30]}"
            )
        return found
    if required:
        raise IcilError(f"give the {what} as a list of columns or a column prefix")
    return []


def validate_table(
    frame: pd.DataFrame, name: str, columns: TableColumns, n_actions: int | None
) -> CheckedTable:
    """Every column checked for its role: bad values are an ``IcilError`` naming the column and rows."""
    roles = (columns.site, columns.stay, columns.hour, columns.action)
    overlap = sorted(set(columns.per_hour) & set(columns.current) | set(columns.covariates) & set(roles))
    if overlap:
        raise IcilError(f"{name}: column(s) {overlap} are listed twice (as covariates and as another role)")
    missing = [c for c in (*roles, *columns.covariates) if c not in frame.columns]
    if missing:
        raise IcilError(
            f"{name}: missing column(s) {missing}; the table has {list(map(str, frame.columns))[:30]}"
        )
    if frame.columns.duplicated().any():
        raise IcilError(
            f"{name}: duplicate column names {sorted(set(frame.columns[frame.columns.duplicated()]))}"
        )
    if not len(frame):
        raise IcilError(f"{name}: the table has no data rows")
    for column in (*roles, *columns.covariates):
        # an hour column of timestamps orders the rows as well as one of numbers
        _check_cells(frame[column], name, column, numeric=column in (columns.action, *columns.covariates))
    sites = _labels(frame[columns.site], name, columns.site)
    bad = ~sites.map(_is_safe_site_name).to_numpy(bool)
    if bad.any():
        raise IcilError(
            f"{name}: column '{columns.site}': site names must be non-empty, without '/', '\\', control "
            f"characters or a leading '.' (they name files) in rows {listed_rows(np.flatnonzero(bad) + 1)} ({ROWS_NOTE})"
        )
    long = sites.map(lambda site: len(site.encode()) > MAX_ENV_NAME).to_numpy(bool)
    if long.any():
        raise IcilError(
            f"{name}: column '{columns.site}': site names longer than {MAX_ENV_NAME} bytes (they name files) "
            f"in rows {listed_rows(np.flatnonzero(long) + 1)} ({ROWS_NOTE}); shorten them"
        )
    return CheckedTable(
        name=name,
        columns=columns,
        sites=sites,
        stays=_labels(frame[columns.stay], name, columns.stay),
        hours=_numeric(frame[columns.hour], name, columns.hour, "hours"),
        actions=_actions(frame[columns.action], name, columns.action, n_actions),
        values={
            c: _numeric(frame[c], name, c, "covariate values", allow_nan=True) for c in columns.covariates
        },
    )


def _check_cells(series: pd.Series, name: str, column: str, numeric: bool) -> None:
    """One plain value per cell (not a list, an array or a table), and in a column of values (the
    action, covariates) no dates or durations, which pandas would turn into counts of nanoseconds."""
    if series.dtype == object:
        nested = series.map(lambda value: isinstance(value, list | tuple | dict | set | np.ndarray))
        nested = nested.to_numpy(bool)
        if nested.any():
            kind = type(series[nested].iloc[0]).__name__
            raise IcilError(
                f"{name}: column '{column}': nested values ({kind}) in rows {listed_rows(np.flatnonzero(nested) + 1)} "
                f"({ROWS_NOTE}); each cell must hold one value: spread a list over columns of its own"
            )
    temporal = (
        pd.api.types.is_datetime64_any_dtype(series)
        or pd.api.types.is_timedelta64_dtype(series)
        or isinstance(series.dtype, pd.PeriodDtype)
    )
    if numeric and temporal:
        raise IcilError(
            f"{name}: column '{column}': dates or times ({series.dtype}), not numbers; convert the column "
            "to a number (e.g. hours since admission) before loading"
        )


def _is_safe_site_name(site: str) -> bool:
    return bool(site.strip()) and not site.startswith(".") and not re.search(r"[/\\\x00-\x1f\x7f]", site)


def listed_rows(rows: np.ndarray, limit: int = 10) -> str:
    rows = np.asarray(rows)
    shown = ", ".join(str(int(r)) for r in rows[:limit])
    return shown + (f" ... ({len(rows)} rows)" if len(rows) > limit else "")


def _labels(series: pd.Series, name: str, column: str) -> pd.Series:
    """Site or stay labels as strings (integer-valued floats written as integers); none missing."""
    missing = series.isna().to_numpy()
    if missing.any():
        raise IcilError(
            f"{name}: column '{column}': missing values in rows {listed_rows(np.flatnonzero(missing) + 1)} ({ROWS_NOTE})"
        )
    if pd.api.types.is_float_dtype(series) and np.all(np.mod(series.to_numpy(), 1) == 0):
        series = series.astype(np.int64)
    return series.astype(str).reset_index(drop=True)


def _numeric(series: pd.Series, name: str, column: str, what: str, allow_nan: bool = False) -> np.ndarray:
    if pd.api.types.is_bool_dtype(series):
        series = series.astype(np.float64)
    converted = pd.to_numeric(series, errors="coerce")
    bad = (converted.isna() & series.notna()).to_numpy()
    if bad.any():
        examples = ", ".join(repr(v) for v in series[bad].unique()[:3])
        raise IcilError(
            f"{name}: column '{column}': non-numeric {what} ({examples}) in rows "
            f"{listed_rows(np.flatnonzero(bad) + 1)} ({ROWS_NOTE})"
        )
    values = converted.to_numpy(np.float64)
    if not allow_nan and np.isnan(values).any():
        raise IcilError(
            f"{name}: column '{column}': missing {what} in rows {listed_rows(np.flatnonzero(np.isnan(values)) + 1)} "
            f"({ROWS_NOTE})"
        )
    if not allow_nan and np.isinf(values).any():
        raise IcilError(
            f"{name}: column '{column}': infinite {what} in rows {listed_rows(np.flatnonzero(np.isinf(values)) + 1)} "
            f"({ROWS_NOTE})"
        )
    return values


def _actions(series: pd.Series, name: str, column: str, n_actions: int | None) -> np.ndarray:
    converted = pd.to_numeric(series, errors="coerce").to_numpy(np.float64)
    missing = np.isnan(converted) & series.isna().to_numpy()
    if missing.any():
        raise IcilError(
            f"{name}: column '{column}': missing actions in rows {listed_rows(np.flatnonzero(missing) + 1)} "
            f"({ROWS_NOTE}); every row needs the clinician's action (remove or fill these rows first)"
        )
    with np.errstate(invalid="ignore"):  # inf % 1 is NaN: refused as not an integer
        bad = np.isnan(converted) | ~np.isfinite(converted) | (np.mod(converted, 1) != 0)
    if bad.any():
        raise IcilError(
            f"{name}: column '{column}': actions must be integers, not {series[bad].iloc[0]!r}, in rows "
            f"{listed_rows(np.flatnonzero(bad) + 1)} ({ROWS_NOTE})"
        )
    if n_actions is not None and (
        isinstance(n_actions, bool) or not isinstance(n_actions, int | np.integer) or n_actions < 1
    ):
        raise IcilError(f"n_actions must be a positive integer, got {n_actions!r}")
    upper = INT32.max if n_actions is None else int(n_actions)
    outside = (converted < 0) | (converted >= upper)
    if outside.any():
        raise IcilError(
            f"{name}: column '{column}': actions outside [0, {upper}) in rows "
            f"{listed_rows(np.flatnonzero(outside) + 1)} ({ROWS_NOTE})"
            + ("" if n_actions is None else "; check n_actions or the action coding")
        )
    return converted.astype(np.int64)
