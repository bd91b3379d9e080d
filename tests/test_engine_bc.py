import jax
import numpy as np
import pytest

from icil.data.transitions import Transitions
from icil.engine.batching import sample_batch, stack_runs
from icil.engine.training import fit
from icil.errors import IcilError
from icil.methods import build_method
from icil.methods.method import DataSpec
from icil.policy.trained import Policy, from_fit


def separable(n=1000, seed=0, n_envs=2):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 5)).astype(np.float32)
    actions = (obs[:, 0] + obs[:, 1] > 0).astype(int)
    return Transitions(
        obs=obs,
        actions=actions,
        next_obs=obs,
        terminated=np.zeros(n, bool),
        env_ids=rng.integers(0, n_envs, n),
        episode_ids=np.zeros(n, int),
        timesteps=np.arange(n),
        env_names=tuple(f"e{i}" for i in range(n_envs)),
        n_actions=2,
    )


def test_bc_fits_a_separable_problem():
    data = separable()
    bc = build_method("bc", DataSpec.of(data), {"steps": 600})
    result = fit(bc, [data], [0, 1])
    policy = from_fit(bc, result.state, (0, 1), {})
    accuracy = (policy.act(data.obs) == data.actions).mean(axis=1)
    assert accuracy.shape == (2,) and (accuracy > 0.97).all()


def test_same_seed_same_parameters_and_seeds_differ():
    data = separable()
    bc = build_method("bc", DataSpec.of(data), {"steps": 50})
    a = fit(bc, [data], [3, 4]).state.params
    b = fit(bc, [data], [3, 4]).state.params
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
        assert not np.array_equal(x[0], x[1])


def test_runs_sample_only_their_own_valid_rows():
    small, large = separable(n=10, seed=1), separable(n=300, seed=2)
    data = stack_runs([small, large], DataSpec.of(small))
    run0 = jax.tree.map(lambda x: x[0], data)
    batch = sample_batch(run0, jax.random.PRNGKey(0), 4096, balanced_envs=False)
    rows = {tuple(r) for r in np.asarray(batch.obs)}
    assert rows <= {tuple(r) for r in small.obs}


def test_balanced_sampling_draws_equally_from_each_env():
    data = separable(n=400, n_envs=2)
    skewed = data.select(np.r_[np.flatnonzero(data.env_ids == 0)[:20], np.flatnonzero(data.env_ids == 1)])
    stacked = jax.tree.map(lambda x: x[0], stack_runs([skewed], DataSpec.of(skewed)))
    batch = sample_batch(stacked, jax.random.PRNGKey(0), 64, balanced_envs=True)
    assert np.bincount(np.asarray(batch.env_ids)).tolist() == [32, 32]


def test_config_rejects_unknown_and_bad_fields():
    spec = DataSpec(5, 2, ("a",))
    with pytest.raises(IcilError, match="unknown config field"):
        build_method("bc", spec, {"stepz": 3})
    with pytest.raises(IcilError, match=r"unknown config field\(s\) '\\n', stepz for BCConfig") as error:
        build_method("bc", spec, {"stepz": 3, "\n": None})  # a stored policy's odd key: still one line
    assert "\n" not in str(error.value)
    with pytest.raises(IcilError, match="'steps' must be at least 1"):
        build_method("bc", spec, {"steps": "0"})
    with pytest.raises(IcilError, match="unknown method"):
        build_method("nope", spec)


def test_policy_save_load_acts_the_same(tmp_path):
    data = separable()
    bc = build_method("bc", DataSpec.of(data), {"steps": 20, "hidden_sizes": [16, 8]})
    result = fit(bc, [data], [0, 1, 2])
    policy = from_fit(bc, result.state, (0, 1, 2), {"note": "x"})
    policy.save(tmp_path / "p")
    loaded = Policy.load(tmp_path / "p")
    assert loaded.seeds == (0, 1, 2) and loaded.method.config.hidden_sizes == (16, 8)
    np.testing.assert_array_equal(loaded.logits(data.obs), policy.logits(data.obs))
    with pytest.raises(IcilError, match="already saved"):
        policy.save(tmp_path / "p")


def test_corrupt_policy_files_are_named(tmp_path):
    data = separable()
    bc = build_method("bc", DataSpec.of(data), {"steps": 5})
    from_fit(bc, fit(bc, [data], [0]).state, (0,), {}).save(tmp_path / "p")
    (tmp_path / "p" / "params.msgpack").write_bytes(b"\x00garbage")
    with pytest.raises(IcilError, match=r"params\.msgpack"):
        Policy.load(tmp_path / "p")
    (tmp_path / "p" / "policy.json").unlink()
    with pytest.raises(IcilError, match=r"policy\.json: file not found"):
        Policy.load(tmp_path / "p")
