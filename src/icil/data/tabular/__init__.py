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

The modules: ``files`` (reading and writing CSV or Parquet), ``validation`` (each column checked
for its role), ``stays`` (rows grouped by stay, covariates forward-filled, sites split),
``history`` (the history observations), ``summary`` (``TableSummary``), ``from_table``
(``transitions_from_table``) and ``to_table`` (``transitions_to_table``).
"""
