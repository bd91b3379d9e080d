"""A long table read from or written to CSV (``.csv``, ``.csv.gz``, ``.tsv``) or Parquet (``.parquet``,
``.pq``), by the file's suffix; a file that is not such a table is an ``IcilError``."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from icil.errors import IcilError, one_line

CSV_SUFFIXES = (".csv", ".csv.gz", ".tsv", ".tsv.gz")


PARQUET_SUFFIXES = (".parquet", ".pq")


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
