import json

import numpy as np
import pytest

from icil.data.manifest import SCHEMA_VERSION
from icil.data.store import load_dataset, save_dataset
from icil.data.transitions import Transitions
from icil.errors import IcilError


def make(n=6, **changes):
    rng = np.random.default_rng(0)
    fields = dict(
        obs=rng.normal(size=(n, 3)),
        actions=rng.integers(0, 2, n),
        next_obs=rng.normal(size=(n, 3)),
        terminated=np.zeros(n, bool),
        env_ids=np.arange(n) % 2,
        episode_ids=np.zeros(n, int),
        timesteps=np.arange(n),
        env_names=("a", "b"),
        n_actions=2,
    )
    fields.update(changes)
    return Transitions(**fields)


def test_frozen_and_typed():
    t = make()
    assert t.obs.dtype == np.float32 and t.actions.dtype == np.int32
    with pytest.raises(ValueError):
        t.obs[0, 0] = 1.0
    with pytest.raises(AttributeError):
        t.obs = t.obs  # frozen dataclass


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(obs=np.zeros((6, 3, 1))), "field 'obs' must have 2"),
        (dict(actions=np.array([0, 1, 2, 0, 1, 0])), "field 'actions' outside"),
        (dict(env_ids=np.array([0, 1, 2, 0, 1, 0])), "field 'env_ids' outside"),
        (dict(next_obs=np.zeros((5, 3))), "field 'next_obs' has 5 rows"),
        (
            dict(obs=np.where(np.eye(6, 3) > 0, np.nan, 0.0)),
            "field 'obs' has non-finite values in rows 0, 1, 2",
        ),
        (dict(actions=np.zeros(6) + 0.5), "field 'actions' must hold integers"),
        (dict(terminated=np.zeros(6, int)), "field 'terminated' must be boolean"),
        (dict(env_names=("a", "a")), "env_names"),
    ],
)
def test_invalid_fields_are_named(changes, message):
    with pytest.raises(IcilError, match=message):
        make(**changes)


def test_save_load_round_trip(tmp_path, cartpole_data):
    path = save_dataset(tmp_path / "ds", cartpole_data, {"suite": {"name": "cartpole"}})
    loaded = load_dataset(path)
    assert loaded.manifest["schema_version"] == SCHEMA_VERSION
    for name, value in cartpole_data.arrays().items():
        np.testing.assert_array_equal(getattr(loaded.transitions, name), value)
    assert loaded.transitions.env_names == cartpole_data.env_names
    assert sorted(p.name for p in path.iterdir()) == ["manifest.json", "train0.npz", "train1.npz"]


def test_save_refuses_to_overwrite(tmp_path, cartpole_data):
    path = save_dataset(tmp_path / "ds", cartpole_data, {})
    before = (path / "train0.npz").read_bytes()
    with pytest.raises(IcilError, match="not empty"):
        save_dataset(path, make(), {})
    assert (path / "train0.npz").read_bytes() == before


@pytest.fixture
def saved(tmp_path):
    return save_dataset(tmp_path / "ds", make(), {})


def test_missing_manifest(tmp_path):
    with pytest.raises(IcilError, match=r"manifest.json: file not found"):
        load_dataset(tmp_path)


def test_missing_env_file(saved):
    (saved / "b.npz").unlink()
    with pytest.raises(IcilError, match=r"b.npz: file not found"):
        load_dataset(saved)


def test_unknown_schema_version(saved):
    manifest = json.loads((saved / "manifest.json").read_text())
    manifest["schema_version"] = 99
    (saved / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(IcilError, match=r"manifest.json: field 'schema_version' is 99"):
        load_dataset(saved)


def rewrite(saved, name, **arrays):
    with np.load(saved / name) as archive:
        content = {k: archive[k] for k in archive.files}
    content.update(arrays)
    np.savez_compressed(saved / name, **content)


def test_wrong_shape(saved):
    rewrite(saved, "a.npz", obs=np.zeros((3, 5), np.float32))
    with pytest.raises(IcilError, match=r"a.npz: field 'obs' has shape \(3, 5\)"):
        load_dataset(saved)


def test_nan_names_file_field_and_row(saved):
    with np.load(saved / "b.npz") as archive:
        obs = archive["obs"].copy()
    obs[1, 2] = np.nan
    rewrite(saved, "b.npz", obs=obs)
    with pytest.raises(IcilError, match=r"b.npz: field 'obs' has non-finite values in rows 1"):
        load_dataset(saved)


def test_missing_field(saved):
    with np.load(saved / "a.npz") as archive:
        content = {k: archive[k] for k in archive.files if k != "actions"}
    np.savez_compressed(saved / "a.npz", **content)
    with pytest.raises(IcilError, match=r"a.npz: field 'actions' is missing"):
        load_dataset(saved)


def test_pickled_arrays_are_refused(saved):
    rewrite(saved, "a.npz", obs=np.array([{"x": 1}], dtype=object))
    with pytest.raises(IcilError, match=r"a.npz: not a readable .npz"):
        load_dataset(saved)
