"""Policies leaving icil: action probabilities per row, and one run exported as a JAX function.

``predict_dataset`` and ``predict_table`` give one row per (run, transition) with the probability of
each action (``p_action_0 .. p_action_{A-1}``), the most probable action (``predicted_action``), the
run and its seed, and what identifies the row: environment, episode and timestep for a dataset; the
table's own site, stay and hour values (so predictions join back onto the table) for a table.

``export_policy`` writes one run as a serialized ``jax.export`` function (``FILE.jaxexport``) that
maps a float32 batch ``(b, obs_dim)``, any ``b``, to action probabilities ``(b, n_actions)``; the
parameters are constants inside it. Running it needs JAX alone (with ``flatbuffers``, which JAX's
deserializer imports), not icil or flax::

    import jax, numpy as np
    call = jax.export.deserialize(open("policy.jaxexport", "rb").read()).call
    probabilities = np.asarray(call(np.zeros((5, obs_dim), np.float32)))

A JSON sidecar (``FILE.jaxexport.json``) records the observation size, action count, method, run,
seed and what the output is.
"""

from __future__ import annotations

import importlib.util
import io
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from icil.data.store import Dataset
from icil.data.tabular.files import read_table
from icil.data.tabular.from_table import build_observations
from icil.data.tabular.stays import fill_covariates, group_stays
from icil.data.tabular.validation import TableColumns, validate_table
from icil.data.transitions import Transitions
from icil.errors import IcilError
from icil.io import atomic_write, check_output_file, write_csv
from icil.policy.trained import Policy

EXPORT_SUFFIX = ".jaxexport"
SIDECAR_SUFFIX = ".json"
DEFAULT_PLATFORMS = ("cpu", "cuda")
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")  # jax.export accepts any name: unknown ones are refused here
PREDICTION_SUFFIXES = (".csv", ".parquet", ".pq")


def probability_columns(n_actions: int) -> list[str]:
    return [f"p_action_{a}" for a in range(n_actions)]


def _run_indices(policy: Policy, runs: int | Sequence[int] | None) -> list[int]:
    """The runs to predict with: all of them (``None``), one, or several, each checked."""
    chosen = range(policy.n_runs) if runs is None else [runs] if np.ndim(runs) == 0 else runs
    return [policy.check_run(run) for run in chosen]


def _prediction_rows(
    policy: Policy, obs: np.ndarray, keys: pd.DataFrame, runs: int | Sequence[int] | None
) -> pd.DataFrame:
    """For each run, ``keys`` (one row per observation) with the run's action probabilities."""
    frames = []
    for run in _run_indices(policy, runs):
        probabilities = policy.predict(obs, run=run)
        frame = keys.reset_index(drop=True)
        frame.insert(0, "run", run)
        frame.insert(1, "seed", policy.seeds[run])
        columns = probability_columns(probabilities.shape[1])
        frame = pd.concat([frame, pd.DataFrame(probabilities, columns=columns)], axis=1)
        frame["predicted_action"] = probabilities.argmax(axis=1)
        frames.append(frame)
    return pd.concat(frames, ignore_index=True)


def predict_dataset(
    policy: Policy, data: Dataset | Transitions, runs: int | Sequence[int] | None = None
) -> pd.DataFrame:
    """One row per run and transition: run, seed, env, episode, timestep, logged_action,
    ``p_action_*`` and ``predicted_action``. A ``Dataset`` is checked against the policy's suite or
    table layout; plain ``Transitions`` only for observation size and action count."""
    if isinstance(data, Dataset):
        policy.check_dataset(data)
        transitions = data.transitions
    else:
        transitions = data
        policy.check_compatible(
            transitions.source, obs_dim=transitions.obs_dim, n_actions=transitions.n_actions
        )
    keys = pd.DataFrame(
        {
            "env": np.asarray(transitions.env_names, dtype=object)[transitions.env_ids],
            "episode": transitions.episode_ids,
            "timestep": transitions.timesteps,
            "logged_action": transitions.actions,
        }
    )
    return _prediction_rows(policy, transitions.obs, keys, runs)


def predict_table(
    policy: Policy,
    table: str | Path | pd.DataFrame,
    runs: int | Sequence[int] | None = None,
    *,
    site_column: str = "site",
    stay_column: str = "stay_id",
    hour_column: str = "hour",
    action_column: str = "action",
) -> pd.DataFrame:
    """One row per run and table row, in table order: the table's site, stay and hour values (under
    their own column names), logged_action (where the table has the action column), ``p_action_*``
    and ``predicted_action``.

    Observations are built as ``icil collect --from-table`` built the policy's training data: the
    covariates, current-only covariates and history recorded in the policy, forward-filled within each
    stay, every site of the table kept (one site is enough: nothing is trained).
    """
    layout = _table_layout(policy)
    roles = (site_column, stay_column, hour_column, action_column)
    if len(set(roles)) != len(roles):
        raise IcilError(f"site, stay, hour and action columns must differ, got {list(roles)}")
    frame, name = read_table(table)
    has_action = action_column in frame.columns
    if not has_action:  # new stays have no logged decision; the validator needs the column
        frame = frame.assign(**{action_column: 0})
    columns = TableColumns(
        *roles, per_hour=tuple(layout["covariates"]), current=tuple(layout["current_covariates"])
    )
    n_actions = policy.method.spec.n_actions
    checked = validate_table(frame, name, columns, n_actions)
    groups = group_stays(checked)
    features, _ = fill_covariates(checked, groups)
    stays = groups.sorted_stays.astype(np.int32)  # ids for the builder; the table's own are reported
    transitions = build_observations(
        checked, groups, features, stays, groups.site_names, layout["history"], n_actions
    )
    # observation i is table row groups.order[i]; argsort inverts that order
    obs = transitions.obs[np.argsort(groups.order)]
    keys = frame[[site_column, stay_column, hour_column]]
    if has_action:
        keys = keys.assign(logged_action=checked.actions)
    return _prediction_rows(policy, obs, keys, runs)


def _table_layout(policy: Policy) -> dict[str, Any]:
    """The table layout recorded in a policy trained on a table (``icil collect --from-table``)."""
    layout = policy.info.get("table")
    if not isinstance(layout, dict):
        suite = policy.info.get("suite")
        trained = f"suite {suite.get('name')}" if isinstance(suite, dict) else "data without a table layout"
        raise IcilError(
            f"the policy {policy.source} was trained on {trained}, not on a table: predict on a dataset "
            "of that suite instead (icil predict --data)"
        )
    for key, kind in (("covariates", list), ("current_covariates", list), ("history", int)):
        if not isinstance(layout.get(key), kind):
            raise IcilError(f"{policy.source}: field 'info.table.{key}' is missing or not a {kind.__name__}")
    return layout


# --------------------------------------------------------------------------- prediction files


def check_prediction_file(path: Path, flag: str = "--out") -> Path:
    """Refuse, before any work, a predictions file icil cannot write (suffix, folder, pyarrow)."""
    path = check_output_file(path, flag)
    if not path.name.lower().endswith(PREDICTION_SUFFIXES):
        raise IcilError(f"{flag} {path}: give a file ending in {', '.join(PREDICTION_SUFFIXES)}")
    if not path.name.lower().endswith(".csv") and importlib.util.find_spec("pyarrow") is None:
        raise IcilError(
            f"{flag} {path}: writing Parquet needs pyarrow: pip install 'icil[clinical]' "
            "(or write a .csv file instead)"
        )
    return path


def write_predictions(frame: pd.DataFrame, path: Path) -> Path:
    """Write predictions as CSV or Parquet (by suffix), atomically."""
    path = check_prediction_file(Path(path))
    if path.name.lower().endswith(".csv"):
        write_csv(frame, path)
    else:
        buffer = io.BytesIO()
        frame.to_parquet(buffer, index=False)
        atomic_write(path, buffer.getvalue())
    return path


# --------------------------------------------------------------------------- JAX export


def sidecar_path(path: Path) -> Path:
    """The JSON description written beside an exported function."""
    return Path(path).with_name(Path(path).name + SIDECAR_SUFFIX)


def check_export_file(path: Path, flag: str = "--out") -> Path:
    """Refuse, before any work, an export file icil cannot write or one without the suffix."""
    path = check_output_file(path, flag)
    if not path.name.endswith(EXPORT_SUFFIX):
        raise IcilError(f"{flag} {path}: give a file ending in {EXPORT_SUFFIX}")
    check_output_file(sidecar_path(path), flag)
    return path


def check_platforms(platforms: Sequence[str]) -> tuple[str, ...]:
    """``platforms`` if they are known JAX platforms, each once."""
    chosen = tuple(platforms)
    unknown = [p for p in chosen if p not in PLATFORMS]
    if not chosen or unknown or len(set(chosen)) != len(chosen):
        raise IcilError(f"platforms {list(chosen)}: give one or more of {', '.join(PLATFORMS)}, each once")
    return chosen


def export_policy(
    policy: Policy, path: Path, run: int = 0, platforms: Sequence[str] = DEFAULT_PLATFORMS
) -> Path:
    """Write run ``run`` as a serialized ``jax.export`` function of a symbolic batch, plus its sidecar.

    The function takes float32 observations ``(b, obs_dim)`` for any ``b`` and returns float32 action
    probabilities ``(b, n_actions)``; it is lowered for each of ``platforms``. It does not check its
    input: non-finite observations give non-finite probabilities (``Policy.predict`` refuses them).
    """
    path = check_export_file(Path(path))
    index = policy.check_run(run)
    platforms = check_platforms(platforms)
    spec, method = policy.method.spec, policy.method
    params = jax.tree.map(lambda x: x[index], policy.params)

    def probabilities(obs: jax.Array) -> jax.Array:
        return jax.nn.softmax(method.logits(params, obs), axis=-1)

    batch = jax.export.symbolic_shape(f"b, {spec.obs_dim}")
    exported = jax.export.export(jax.jit(probabilities), platforms=platforms)(
        jax.ShapeDtypeStruct(batch, jnp.float32)
    )
    sidecar = {
        "usage": "jax.export.deserialize(open(FILE, 'rb').read()).call(obs); needs jax and flatbuffers only",
        "jax_version": jax.__version__,
        "platforms": list(exported.platforms),
        "input": f"float32 observations (batch, {spec.obs_dim}), any batch size",
        "output": f"float32 action probabilities (batch, {spec.n_actions}): softmax of the policy's logits",
        "obs_dim": spec.obs_dim,
        "n_actions": spec.n_actions,
        "method": method.name,
        "run": index,
        "seed": policy.seeds[index],
        "policy": policy.source,
        "env_names": list(spec.env_names),
        "suite": policy.info.get("suite"),
        "table": _table_columns(policy.info.get("table")),
    }
    atomic_write(path, bytes(exported.serialize()))
    atomic_write(sidecar_path(path), (json.dumps(sidecar, indent=2, sort_keys=True) + "\n").encode())
    return path


def _table_columns(table: Any) -> dict[str, Any] | None:
    """What a user needs to build the observations of a table policy (not the training counts)."""
    if not isinstance(table, dict):
        return None
    return {k: table.get(k) for k in ("covariates", "current_covariates", "history")}


def load_exported(path: Path) -> Callable[[np.ndarray], np.ndarray]:
    """The function in a ``.jaxexport`` file: float32 ``(b, obs_dim)`` to probabilities ``(b, A)``.

    Uses only ``jax.export.deserialize``; the module docstring shows the same without icil.
    """
    path = Path(path)
    try:
        exported = jax.export.deserialize(bytearray(path.read_bytes()))
    except OSError as error:
        raise IcilError(f"{path}: cannot read the file ({error.strerror})") from None
    except Exception as error:  # flatbuffers and jax raise many types for foreign bytes
        raise IcilError(
            f"{path}: not a jax.export file ({type(error).__name__}); is it made by 'icil export-policy'?"
        ) from None

    def call(obs: np.ndarray) -> np.ndarray:
        return np.asarray(exported.call(jnp.asarray(obs, dtype=jnp.float32)))

    return call
