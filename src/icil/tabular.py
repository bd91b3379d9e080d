"""Your own data: ``Transitions`` from a long table of ICU stays, and cohorts back out to such a table.

The table has one row per stay and hour, with columns for the site (hospital), the stay id, the hour,
the clinician's action and the covariates; CSV (``.csv``, ``.csv.gz``, ``.tsv``) or Parquet
(``.parquet``, ``.pq``), or a pandas DataFrame. Each site is one environment.

Observations are built as in the ``icu-hospitals`` suite: the per-hour covariates of the last
``history`` rows of the stay concatenated, oldest first, with zeros before admission, then the
*current-only* covariates (``current_covariates``/``current_prefix``: columns used for the current hour
only, such as the suite's spurious features). ``next_obs`` of a row is the observation of the stay's
next row; the last row of a stay is terminal and its ``next_obs`` is the window shifted by one with a
zero frame (no covariates after the stay). History counts rows: gaps in the hours are allowed and are
counted in the summary. ``timesteps`` is the row's position in its stay (0 at admission).

Validation: every problem is an ``IcilError`` naming the column and the rows, numbered from 1 over the
data rows (the header is not counted; in a CSV, data row n is line n + 1). Covariates are forward-filled
within each stay (the summary counts the cells filled per column); a value still missing after the fill
(before a stay's first measurement) is an error, as is a missing action. **No row is ever excluded**:
the summary's row counts add up to the rows of the table. Impute, or remove rows yourself, before loading.

Stay ids that are all integers (in int32 range) become the episode ids; other ids are renumbered
0, 1, ... per site in order of first appearance (``summary.renumbered_stays``). Training sites keep
their order of first appearance in the table.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from icil.data import MAX_ENV_NAME, Transitions, one_line
from icil.errors import IcilError

ROWS_NOTE = "data rows numbered from 1, header excluded"
CSV_SUFFIXES = (".csv", ".csv.gz", ".tsv", ".tsv.gz")
PARQUET_SUFFIXES = (".parquet", ".pq")
_INT32 = np.iinfo(np.int32)
_FLOAT32_MAX = float(np.finfo(np.float32).max)
_INTEGER = re.compile(r"^\s*[+-]?\d+\s*$")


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


@dataclass(frozen=True)
class TableSummary:
    """What the loader read and built; nothing is excluded, so ``rows`` adds up to ``n_rows``."""

    source: str
    n_rows: int
    history: int
    covariates: tuple[str, ...]
    current_covariates: tuple[str, ...]
    n_actions: int
    n_actions_inferred: bool
    train_sites: tuple[str, ...]
    test_site: str | None
    stays: dict[str, int]
    rows: dict[str, int]
    action_counts: dict[str, list[int]]
    forward_filled: dict[str, int] = field(default_factory=dict)
    stays_with_hour_gaps: int = 0
    renumbered_stays: bool = False

    @property
    def obs_dim(self) -> int:
        return self.history * len(self.covariates) + len(self.current_covariates)

    def to_json(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "n_rows": self.n_rows,
            "excluded_rows": 0,
            "history": self.history,
            "covariates": list(self.covariates),
            "current_covariates": list(self.current_covariates),
            "obs_dim": self.obs_dim,
            "n_actions": self.n_actions,
            "n_actions_inferred": self.n_actions_inferred,
            "train_sites": list(self.train_sites),
            "test_site": self.test_site,
            "stays": dict(self.stays),
            "rows": dict(self.rows),
            "action_counts": {k: list(v) for k, v in self.action_counts.items()},
            "forward_filled": dict(self.forward_filled),
            "stays_with_hour_gaps": self.stays_with_hour_gaps,
            "renumbered_stays": self.renumbered_stays,
        }

    def lines(self) -> list[str]:
        """A human-readable report, one line each."""
        out = [
            f"{self.source}: {self.n_rows} rows, none excluded; "
            f"{len(self.covariates)} covariates x {self.history} hours + {len(self.current_covariates)} "
            f"current-only = {self.obs_dim} features, {self.n_actions} actions"
            + (" (inferred)" if self.n_actions_inferred else "")
        ]
        for site in (*self.train_sites, *([self.test_site] if self.test_site else [])):
            role = "test" if site == self.test_site else "train"
            out.append(
                f"  {role} site {site}: {self.stays[site]} stays, {self.rows[site]} rows, "
                f"actions {self.action_counts[site]}"
            )
        filled = {k: v for k, v in self.forward_filled.items() if v}
        if filled:
            out.append(
                f"  forward-filled {sum(filled.values())} missing covariate values in {len(filled)} columns"
            )
        if self.stays_with_hour_gaps:
            out.append(f"  {self.stays_with_hour_gaps} stays skip hours (history counts rows)")
        if self.renumbered_stays:
            out.append("  stay ids are not all integers: renumbered per site in order of appearance")
        return out


def read_table(source: str | Path | pd.DataFrame) -> tuple[pd.DataFrame, str]:
    """The table as a DataFrame (with a fresh 0..n-1 index) and a name for messages."""
    if isinstance(source, pd.DataFrame):
        return source.reset_index(drop=True), "<table>"
    path = Path(source)
    name = path.name.lower()
    formats = ", ".join(CSV_SUFFIXES + PARQUET_SUFFIXES)
    if not path.is_file():
        raise IcilError(f"{path}: file not found")
    if not name.endswith(CSV_SUFFIXES + PARQUET_SUFFIXES):
        raise IcilError(f"{path}: unknown table format; use one of {formats}")
    if path.stat().st_size == 0:
        raise IcilError(f"{path}: the file is empty (0 bytes); it needs a header row and data rows")
    if name.endswith((".csv", ".tsv")) and not _looks_like_text(path):
        raise IcilError(
            f"{path}: binary content in a {path.suffix} file; save the table as UTF-8 text or Parquet"
        )
    try:
        if name.endswith(CSV_SUFFIXES):
            sep = "\t" if ".tsv" in name else ","
            # pandas renames a repeated column name ('x', 'x.1'): the header is checked as written
            header = pd.read_csv(path, sep=sep, header=None, nrows=1, dtype=str, keep_default_na=False)
            _check_header([str(v) for v in header.iloc[0]] if len(header) else [], path)
            frame = pd.read_csv(path, sep=sep)
        else:
            frame = pd.read_parquet(path)
    except IcilError:
        raise
    except Exception as error:  # pandas and pyarrow raise many types
        raise IcilError(
            f"{path}: cannot read the table ({type(error).__name__}: {one_line(error)})"
        ) from None
    return frame.reset_index(drop=True), str(path)


def _check_header(names: list[str], path: Path) -> None:
    repeated = sorted({n for n in names if n and names.count(n) > 1})  # pandas names blank ones apart
    if repeated:
        raise IcilError(
            f"{path}: the header names column(s) {repeated} more than once; each column needs a name of its own"
        )


def _looks_like_text(path: Path, size: int = 65536) -> bool:
    """Whether the start of ``path`` is UTF-8 text without NUL bytes (a cut multi-byte character is fine)."""
    with path.open("rb") as stream:
        head = stream.read(size)
    if b"\x00" in head:
        return False
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as error:
        return error.start >= len(head) - 3
    return True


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
    _check_history(history)
    keys = (site_column, stay_column, hour_column, action_column)
    if len(set(keys)) != len(keys):
        raise IcilError(f"site, stay, hour and action columns must differ, got {list(keys)}")
    per_hour = _select(frame, name, covariates, covariate_prefix, "covariates", required=True)
    current = _select(frame, name, current_covariates, current_prefix, "current_covariates", required=False)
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
    episode_ids, renumbered = _episode_ids(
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


def _check_history(history: Any) -> None:
    if isinstance(history, bool) or not isinstance(history, int | np.integer) or history < 1:
        raise IcilError(f"history must be a positive integer, got {history!r}")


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
            f"characters or a leading '.' (they name files) in rows {_rows(np.flatnonzero(bad) + 1)} ({ROWS_NOTE})"
        )
    long = sites.map(lambda site: len(site.encode()) > MAX_ENV_NAME).to_numpy(bool)
    if long.any():
        raise IcilError(
            f"{name}: column '{columns.site}': site names longer than {MAX_ENV_NAME} bytes (they name files) "
            f"in rows {_rows(np.flatnonzero(long) + 1)} ({ROWS_NOTE}); shorten them"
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
                f"{name}: column '{column}': nested values ({kind}) in rows {_rows(np.flatnonzero(nested) + 1)} "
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
            f"{table.name}: column '{hour}': duplicate hours within a stay in rows {_rows(rows[pairs])} "
            f"({ROWS_NOTE}); each stay needs one row per hour"
        )
    unsorted = same & (step < 0)
    if unsorted.any():
        where = np.flatnonzero(unsorted) + 1
        raise IcilError(
            f"{table.name}: column '{hour}': hours go backwards within a stay in rows "
            f"{_rows(rows[order[where]])} ({ROWS_NOTE}); sort each stay by hour"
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
                f"in rows {_rows(np.sort(rows[still]))} ({ROWS_NOTE}); these stays have no earlier value to "
                "carry forward: impute them before loading"
            )
        # Observations are float32: a larger value would become inf.
        infinite = ~(np.abs(features[column].to_numpy()) <= _FLOAT32_MAX)
        if infinite.any():
            raise IcilError(
                f"{table.name}: column '{column}': infinite values (or beyond the float32 range) in rows "
                f"{_rows(np.sort(rows[infinite]))} ({ROWS_NOTE})"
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


def write_table(table: pd.DataFrame, path: str | Path, float_format: str | None = None) -> Path:
    """Write a table as CSV or Parquet, by the path's suffix (``float_format`` applies to CSV)."""
    path = Path(path)
    name = path.name.lower()
    path.parent.mkdir(parents=True, exist_ok=True)
    if name.endswith(CSV_SUFFIXES):
        table.to_csv(path, index=False, sep="\t" if ".tsv" in name else ",", float_format=float_format)
    elif name.endswith(PARQUET_SUFFIXES):
        table.to_parquet(path, index=False)
    else:
        raise IcilError(
            f"{path}: unknown table format; use one of {', '.join(CSV_SUFFIXES + PARQUET_SUFFIXES)}"
        )
    return path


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


def _select(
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


def _rows(rows: np.ndarray, limit: int = 10) -> str:
    rows = np.asarray(rows)
    shown = ", ".join(str(int(r)) for r in rows[:limit])
    return shown + (f" ... ({len(rows)} rows)" if len(rows) > limit else "")


def _labels(series: pd.Series, name: str, column: str) -> pd.Series:
    """Site or stay labels as strings (integer-valued floats written as integers); none missing."""
    missing = series.isna().to_numpy()
    if missing.any():
        raise IcilError(
            f"{name}: column '{column}': missing values in rows {_rows(np.flatnonzero(missing) + 1)} ({ROWS_NOTE})"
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
            f"{_rows(np.flatnonzero(bad) + 1)} ({ROWS_NOTE})"
        )
    values = converted.to_numpy(np.float64)
    if not allow_nan and np.isnan(values).any():
        raise IcilError(
            f"{name}: column '{column}': missing {what} in rows {_rows(np.flatnonzero(np.isnan(values)) + 1)} "
            f"({ROWS_NOTE})"
        )
    if not allow_nan and np.isinf(values).any():
        raise IcilError(
            f"{name}: column '{column}': infinite {what} in rows {_rows(np.flatnonzero(np.isinf(values)) + 1)} "
            f"({ROWS_NOTE})"
        )
    return values


def _actions(series: pd.Series, name: str, column: str, n_actions: int | None) -> np.ndarray:
    converted = pd.to_numeric(series, errors="coerce").to_numpy(np.float64)
    missing = np.isnan(converted) & series.isna().to_numpy()
    if missing.any():
        raise IcilError(
            f"{name}: column '{column}': missing actions in rows {_rows(np.flatnonzero(missing) + 1)} "
            f"({ROWS_NOTE}); every row needs the clinician's action (remove or fill these rows first)"
        )
    with np.errstate(invalid="ignore"):  # inf % 1 is NaN: refused as not an integer
        bad = np.isnan(converted) | ~np.isfinite(converted) | (np.mod(converted, 1) != 0)
    if bad.any():
        raise IcilError(
            f"{name}: column '{column}': actions must be integers, not {series[bad].iloc[0]!r}, in rows "
            f"{_rows(np.flatnonzero(bad) + 1)} ({ROWS_NOTE})"
        )
    if n_actions is not None and (
        isinstance(n_actions, bool) or not isinstance(n_actions, int | np.integer) or n_actions < 1
    ):
        raise IcilError(f"n_actions must be a positive integer, got {n_actions!r}")
    upper = _INT32.max if n_actions is None else int(n_actions)
    outside = (converted < 0) | (converted >= upper)
    if outside.any():
        raise IcilError(
            f"{name}: column '{column}': actions outside [0, {upper}) in rows "
            f"{_rows(np.flatnonzero(outside) + 1)} ({ROWS_NOTE})"
            + ("" if n_actions is None else "; check n_actions or the action coding")
        )
    return converted.astype(np.int64)


def _episode_ids(
    stays: np.ndarray, site_codes: np.ndarray, stay_codes: np.ndarray
) -> tuple[np.ndarray, bool]:
    """Stay ids as int32 episode ids when they are all integers, else per-site appearance order."""
    if all(_INTEGER.match(s) for s in stays):
        values = [int(s) for s in stays]  # compared as Python ints: an id past int64 must not overflow
        if min(values) >= _INT32.min and max(values) <= _INT32.max:
            return np.array(values, dtype=np.int32), False
    ids = np.empty(len(stays), dtype=np.int32)
    for site in np.unique(site_codes):
        mask = site_codes == site
        ids[mask] = pd.factorize(stay_codes[mask], sort=False)[0]
    return ids, True
