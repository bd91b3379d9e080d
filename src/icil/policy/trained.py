"""Trained policies: parameters of one or more runs, saved as msgpack plus a JSON config.

A policy directory holds ``policy.json`` (schema version, method, config, data spec, seeds,
provenance) and ``params.msgpack`` (the policy parameters with a leading run axis, written by
``flax.serialization.msgpack_serialize``, which stores plain arrays and never pickles). Loading
checks every field of ``policy.json`` and every parameter's shape, dtype and finiteness against the
method's networks; saving refuses non-finite parameters. ``check_compatible`` refuses data or a
suite that the policy was not trained for.
"""

from __future__ import annotations

import functools
import json
import reprlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from icil.data.json_files import json_int, read_json_object
from icil.data.store import Dataset
from icil.errors import IcilError, one_line
from icil.io import atomic_write
from icil.methods import build_method, get_method
from icil.methods.method import DataSpec, Method, MethodConfig, Params

SCHEMA_VERSION = 1
CONFIG_FILE = "policy.json"
PARAMS_FILE = "params.msgpack"
_HINT = "is it a policy made by 'icil train'?"


@dataclass(frozen=True)
class Policy:
    """The policies of ``len(seeds)`` runs of one method, acting on raw observations."""

    method: Method
    params: Params  # leading axis: run
    seeds: tuple[int, ...]
    info: Mapping[str, Any] = field(default_factory=dict)
    source: str = field(default="<memory>", compare=False)

    @property
    def n_runs(self) -> int:
        return len(self.seeds)

    def logits(self, obs: np.ndarray) -> np.ndarray:
        """Logits ``(runs, n, actions)`` for observations ``(runs, n, d)``, or ``(n, d)`` for all runs
        (frame policies: uint8 stacks ``(runs, n, 4, 84, 84)`` or ``(n, 4, 84, 84)``)."""
        spec = self.method.spec
        if spec.is_frames and np.asarray(obs).dtype != np.uint8:
            raise IcilError(f"a policy on frames takes uint8 frame stacks, got {np.asarray(obs).dtype}")
        obs = np.asarray(obs, dtype=np.uint8 if spec.is_frames else np.float32)
        shape = spec.input_shape
        if obs.ndim == len(shape) + 1:
            obs = np.broadcast_to(obs, (self.n_runs, *obs.shape))
        if obs.ndim != len(shape) + 2 or obs.shape[0] != self.n_runs or obs.shape[2:] != shape:
            raise IcilError(
                f"observations of shape {obs.shape} do not fit a policy of {self.n_runs} run(s) "
                f"on observations of shape {shape}"
            )
        program = _logits_program(type(self.method), self.method.config, self.method.spec)
        return np.asarray(program(self.params, jnp.asarray(obs)))

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Greedy actions ``(runs, n)``: the argmax of the logits."""
        if np.ndim(obs) == 1:
            raise IcilError(
                f"act takes a batch of observations (n, {self.method.spec.obs_dim}) for every run, got one "
                f"observation of shape {np.shape(obs)}: use predict(obs, run=...) for one observation"
            )
        return self.logits(obs).argmax(axis=-1)

    def predict(self, obs: np.ndarray, run: int = 0) -> np.ndarray:
        """Action probabilities (softmax of the logits) of run ``run``: ``(A,)`` for one observation
        ``(d,)``, ``(n, A)`` for a batch ``(n, d)``."""
        index = self.check_run(run)
        batch = self._checked_observations(obs)
        logits = self.run(index).logits(batch.reshape(-1, batch.shape[-1]))[0].astype(np.float64)
        probabilities = np.exp(logits - logits.max(axis=-1, keepdims=True))
        probabilities /= probabilities.sum(axis=-1, keepdims=True)
        return probabilities.reshape(*batch.shape[:-1], self.method.spec.n_actions)

    def check_run(self, run: int) -> int:
        """``run`` if it indexes one of the policy's runs (0 to ``n_runs - 1``)."""
        if isinstance(run, bool) or not isinstance(run, int | np.integer) or not 0 <= run < self.n_runs:
            raise IcilError(
                f"run {run!r} is out of range: the policy {self.source} has {self.n_runs} run(s), "
                f"numbered 0 to {self.n_runs - 1}"
            )
        return int(run)

    def _checked_observations(self, obs: np.ndarray) -> np.ndarray:
        """``obs`` as float32 ``(d,)`` or ``(n, d)``, finite, with the policy's observation size."""
        expected = self.method.spec.obs_dim
        try:
            with np.errstate(over="ignore", invalid="ignore"):  # too large for float32: refused below
                values = np.asarray(obs, dtype=np.float32)
        except (TypeError, ValueError) as error:
            raise IcilError(f"observations must be numbers ({one_line(error)})") from None
        if values.ndim not in (1, 2):
            raise IcilError(
                f"observations of shape {values.shape}: give one observation ({expected},) "
                f"or a batch (n, {expected})"
            )
        if values.shape[-1] != expected:
            raise IcilError(
                f"observations have {values.shape[-1]} features; the policy {self.source} expects "
                f"{expected} (the size of the observations it was trained on)"
            )
        finite = np.isfinite(values).reshape(-1, expected).all(axis=1)
        if not finite.all():
            rows = ", ".join(str(r) for r in np.flatnonzero(~finite)[:10])
            raise IcilError(
                f"observations have non-finite values (NaN, inf, or beyond the float32 range) in row(s) "
                f"{rows} (numbered from 0)"
            )
        return values

    def run(self, index: int) -> Policy:
        """The policy of one run."""
        index = self.check_run(index)
        params = jax.tree.map(lambda x: x[index : index + 1], self.params)
        return Policy(self.method, params, (self.seeds[index],), self.info, self.source)

    def check_compatible(
        self,
        target: str,
        *,
        obs_dim: int,
        n_actions: int,
        suite: Mapping[str, Any] | None = None,
        table: Mapping[str, Any] | None = None,
    ) -> None:
        """Refuse to evaluate on ``target`` (a dataset or suite, named in the message) unless it has the
        policy's observation size and action count and, where both record one, the same suite (as in
        ``ControlSuite.to_json``) or the same table layout (covariates, current covariates, history)."""
        spec = self.method.spec
        trained = f"the policy {self.source} was trained on"
        if obs_dim != spec.obs_dim:
            raise IcilError(f"{target} has {obs_dim}-dimensional observations; {trained} {spec.obs_dim}")
        if n_actions != spec.n_actions:
            raise IcilError(
                f"{target} has {n_actions} actions; {trained} {spec.n_actions}: evaluate it on data "
                "with the same action coding"
            )
        own_suite, own_table = _as_mapping(self.info.get("suite")), _as_mapping(self.info.get("table"))
        suite, table = _as_mapping(suite), _as_mapping(table)
        if own_suite and suite and _json_key(own_suite) != _json_key(suite):
            keys = sorted(set(own_suite) | set(suite))
            raise IcilError(
                f"{target} is suite {suite.get('name')} ({_described(suite, own_suite, keys)}); {trained} "
                f"suite {own_suite.get('name')} ({_described(own_suite, suite, keys)}): evaluate it on the "
                "suite it was trained on"
            )
        if (own_suite and table) or (own_table and suite):
            what = f"suite {suite.get('name')}" if suite else "a table of your own"
            source = f"suite {own_suite.get('name')}" if own_suite else "a table of your own"
            raise IcilError(f"{target} is {what}; {trained} {source}")
        layout = ["covariates", "current_covariates", "history"]
        if own_table and table and any(own_table.get(k) != table.get(k) for k in layout):
            raise IcilError(
                f"{target} is a table with {_described(table, own_table, layout)}; {trained} a table "
                f"with {_described(own_table, table, layout)}"
            )

    def check_dataset(self, dataset: Dataset) -> None:
        """``check_compatible`` for a loaded dataset (``icil evaluate --data``)."""
        self.check_compatible(
            str(dataset.path),
            obs_dim=dataset.transitions.obs_dim,
            n_actions=dataset.transitions.n_actions,
            suite=dataset.manifest.get("suite"),
            table=dataset.manifest.get("table"),
        )

    def check_suite(self, suite: Any) -> None:
        """``check_compatible`` for a suite (anything with ``name``, ``obs_dim``, ``n_actions``, ``to_json``)."""
        self.check_compatible(
            f"suite {suite.name}", obs_dim=suite.obs_dim, n_actions=suite.n_actions, suite=suite.to_json()
        )

    def check_finite(self, where: str) -> Params:
        """The parameters as numpy arrays, refused (the error starting with ``where``) where a run's
        are not finite: what ``save`` refuses, checked before a command writes anything."""
        params = jax.tree.map(np.asarray, self.params)
        for name, value in _named_leaves(params):
            _check_finite(value, name, self.seeds, where)
        return params

    def save(self, path: Path) -> Path:
        """Write the policy directory; refuses to overwrite a policy or to save non-finite parameters."""
        path = Path(path)
        if (path / CONFIG_FILE).exists():
            raise IcilError(f"{path}: a policy is already saved there; choose another --out")
        params = self.check_finite(f"{path}: nothing saved")
        config = {
            "schema_version": SCHEMA_VERSION,
            "method": self.method.name,
            "config": self.method.config.to_dict(),
            "spec": {
                "obs_dim": self.method.spec.obs_dim,
                "n_actions": self.method.spec.n_actions,
                "env_names": list(self.method.spec.env_names),
                **({"obs_shape": list(self.method.spec.obs_shape)} if self.method.spec.is_frames else {}),
            },
            "seeds": list(self.seeds),
            "info": dict(self.info),
        }
        path.mkdir(parents=True, exist_ok=True)
        atomic_write(path / PARAMS_FILE, serialization.msgpack_serialize(serialization.to_state_dict(params)))
        atomic_write(path / CONFIG_FILE, (json.dumps(config, indent=2, sort_keys=True) + "\n").encode())
        return path

    @classmethod
    def load(cls, path: Path) -> Policy:
        """Load a policy directory written by ``save``; nothing on disk is changed."""
        path = Path(path)
        config_path, params_path = path / CONFIG_FILE, path / PARAMS_FILE
        config = read_json_object(config_path, _HINT)
        if not params_path.is_file():
            raise IcilError(f"{params_path}: file not found ({_HINT})")
        method, seeds, info = _parse_config(config, config_path)
        params = _read_params(params_path, method, seeds)
        return cls(method, params, seeds, info, str(path))


@functools.lru_cache(maxsize=16)
def _logits_program(kind: type[Method], config: MethodConfig, spec: DataSpec) -> Callable:
    """One compiled logits program per (method, config, data spec), shared by every policy that
    has them; bounded, so a long session of many configs does not keep every program."""
    return jax.jit(jax.vmap(kind(config, spec).logits, in_axes=(0, 0)))


def _parse_config(config: dict[str, Any], file: Path) -> tuple[Method, tuple[int, ...], dict[str, Any]]:
    """The method, seeds and provenance that ``policy.json`` describes, every field checked."""
    for key in ("schema_version", "method", "config", "spec", "seeds"):
        if key not in config:
            raise IcilError(f"{file}: field '{key}' is missing")
    version = config["schema_version"]
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise IcilError(
            f"{file}: field 'schema_version' is {version!r}; this version of icil reads schema {SCHEMA_VERSION}"
        )
    spec = _parse_spec(config["spec"], file)
    seeds = config["seeds"]
    if not isinstance(seeds, list) or not seeds:
        raise IcilError(f"{file}: field 'seeds' must be a non-empty list of integers, got {seeds!r}")
    seeds = tuple(json_int(seed, file, f"seeds[{i}]", 0) for i, seed in enumerate(seeds))
    info = config.get("info", {})
    if not isinstance(info, dict):
        raise IcilError(f"{file}: field 'info' must be an object, got {info!r}")
    for key in ("suite", "table"):
        if not isinstance(info.get(key), dict | None):
            raise IcilError(f"{file}: field 'info.{key}' must be an object or null, got {info[key]!r}")
    if not isinstance(config["method"], str):
        raise IcilError(f"{file}: field 'method' must be a method name, got {config['method']!r}")
    if not isinstance(config["config"], dict):
        raise IcilError(f"{file}: field 'config' must be an object, got {config['config']!r}")
    try:
        method = build_method(config["method"], spec, config["config"])
    except IcilError as error:
        raise IcilError(f"{file}: field '{_field_of(error)}': {error}") from None
    except (TypeError, ValueError) as error:  # a config value of the wrong JSON type
        raise IcilError(f"{file}: field 'config' is not valid ({one_line(error)})") from None
    return method, seeds, info


def _field_of(error: IcilError) -> str:
    return "config" if str(error).startswith(("config field", "unknown config")) else "method"


def _parse_spec(spec: Any, file: Path) -> DataSpec:
    if not isinstance(spec, dict):
        raise IcilError(f"{file}: field 'spec' must be an object, got {spec!r}")
    for key in ("obs_dim", "n_actions", "env_names"):
        if key not in spec:
            raise IcilError(f"{file}: field 'spec.{key}' is missing")
    names = spec["env_names"]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise IcilError(f"{file}: field 'spec.env_names' must be a non-empty list of names, got {names!r}")
    shape = spec.get("obs_shape")
    if shape is not None:
        if not isinstance(shape, list) or shape != [4, 84, 84]:
            raise IcilError(
                f"{file}: field 'spec.obs_shape' must be [4, 84, 84] (frame stacks), got {shape!r}"
            )
        shape = tuple(shape)
    return DataSpec(
        obs_dim=json_int(spec["obs_dim"], file, "spec.obs_dim", 1),
        n_actions=json_int(spec["n_actions"], file, "spec.n_actions", 1),
        env_names=tuple(names),
        obs_shape=shape,
    )


def _param_shapes(method: Method, n_runs: int) -> Params:
    """Shapes and dtypes of ``n_runs`` runs' policy parameters, traced without running ``init``."""

    def policy_params(seeds: jax.Array) -> Params:
        return method.policy_params(jax.vmap(method.init)(jax.vmap(jax.random.PRNGKey)(seeds)))

    return jax.eval_shape(policy_params, jax.ShapeDtypeStruct((n_runs,), jnp.int32))


def _read_params(file: Path, method: Method, seeds: tuple[int, ...]) -> Params:
    template = _param_shapes(method, len(seeds))
    mismatch = f"{file}: parameters do not match {method.name}'s networks for this policy.json"
    try:
        raw = serialization.msgpack_restore(file.read_bytes())
        params = serialization.from_state_dict(template, raw)
    except OSError as error:
        raise IcilError(f"{file}: cannot read the file ({one_line(error.strerror)})") from None
    except Exception as error:  # msgpack and flax raise many types for damaged or foreign bytes
        raise IcilError(f"{mismatch} ({type(error).__name__}: {one_line(error)})") from None
    restored = jax.tree.structure(serialization.to_state_dict(params))
    if jax.tree.structure(params) != jax.tree.structure(template) or jax.tree.structure(raw) != restored:
        raise IcilError(f"{mismatch} (the networks' parameter names differ)")
    for (name, value), expected in zip(_named_leaves(params), jax.tree.leaves(template), strict=True):
        if (
            not isinstance(value, np.ndarray)
            or value.shape != expected.shape
            or value.dtype != expected.dtype
        ):
            got = (
                f"{value.dtype}{list(value.shape)}" if isinstance(value, np.ndarray) else type(value).__name__
            )
            raise IcilError(
                f"{file}: parameter '{name}' is {got}, the config implies {expected.dtype}{list(expected.shape)}"
            )
        _check_finite(value, name, seeds, str(file))
    return jax.tree.map(jnp.asarray, params)


def _named_leaves(params: Params) -> list[tuple[str, Any]]:
    """Each parameter array with its path, e.g. ``params/Dense_0/kernel``."""
    leaves, _ = jax.tree_util.tree_flatten_with_path(params)
    return [("/".join(_key_name(k) for k in path), value) for path, value in leaves]


def _key_name(key: Any) -> str:
    for attribute in ("key", "idx", "name"):
        if hasattr(key, attribute):
            return str(getattr(key, attribute))
    return str(key)


def _check_finite(value: np.ndarray, name: str, seeds: tuple[int, ...], where: str) -> None:
    finite = np.isfinite(value.reshape(len(value), -1)).all(axis=1) if value.size else np.ones(0, bool)
    if not finite.all():
        runs = np.flatnonzero(~finite)
        shown = ", ".join(f"{run} (seed {seeds[run]})" for run in runs if run < len(seeds))
        raise IcilError(
            f"{where}: parameter '{name}' has non-finite values in run(s) {shown}; "
            "training diverged: retrain with a smaller learning_rate"
        )


def _json_key(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def _as_mapping(value: Any) -> Mapping[str, Any]:
    """A recorded suite or table as a mapping (empty when none is recorded)."""
    if not value:
        return {}
    return value if isinstance(value, Mapping) else {"name": value}


def _described(this: Mapping[str, Any], other: Mapping[str, Any], keys: list[str]) -> str:
    """The fields of ``this`` that differ from ``other``, e.g. ``n_spurious=6, stride=5``."""
    return ", ".join(f"{k}={reprlib.repr(this.get(k))}" for k in keys if this.get(k) != other.get(k))


def from_fit(method: Method, state: Any, seeds: tuple[int, ...], info: Mapping[str, Any]) -> Policy:
    """The policy of trained states (leading run axis) returned by ``fit``."""
    if get_method(method.name) is not type(method):
        raise IcilError(f"method {method.name} is not the registered class {type(method).__name__}")
    return Policy(method, method.policy_params(state), tuple(seeds), dict(info))
