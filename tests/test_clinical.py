"""The icu-hospitals suite on ICU-Sepsis: cohorts, spurious features, clinicians' probabilities."""

from __future__ import annotations

import numpy as np
import pytest

from icil.data.store import load_dataset, save_dataset
from icil.envs.sepsis_mdp import COVARIATE_NAMES, N_COVARIATES, load_sepsis_mdp, vasopressor_given
from icil.errors import IcilError
from icil.suites.clinical import clinical_suite_from_json, get_clinical_suite

FIELDS = ("obs", "actions", "next_obs", "terminated", "env_ids", "episode_ids", "timesteps")
N_PATIENTS = 50


def assert_same(a, b):
    assert a.env_names == b.env_names and a.n_actions == b.n_actions
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def binomial_bound(p: float, n: int, sigmas: float = 5.0) -> float:
    return sigmas * np.sqrt(max(p * (1 - p), 1e-4) / n)


@pytest.fixture(scope="module")
def suite():
    return get_clinical_suite(n_patients=N_PATIENTS)


@pytest.fixture(scope="module")
def cohorts(suite):
    return suite.cohorts(seed=0)


def test_package_arrays():
    mdp = load_sepsis_mdp()
    assert mdp.n_states == 716 and mdp.covariates.shape == (716, 47) == (716, N_COVARIATES)
    assert len(COVARIATE_NAMES) == 47
    np.testing.assert_allclose(mdp.policy[:713].sum(axis=1), 1.0)
    np.testing.assert_allclose(mdp.transitions.sum(axis=2), 1.0)
    assert mdp.initial[713:].sum() == 0.0 and np.isclose(mdp.initial.sum(), 1.0)
    assert not mdp.covariates[713:].any()  # terminal states carry no covariates


def test_shapes_and_names(suite, cohorts):
    train, test, probabilities = cohorts
    assert suite.obs_dim == 4 * 47 + 20 == 208 == train.obs_dim == test.obs_dim
    assert train.env_names == suite.train_env_names == ("hospital-1", "hospital-2")
    assert test.env_names == (suite.test_env_name,) == ("hospital-3",)
    assert train.n_actions == test.n_actions == 2
    assert set(np.unique(train.env_ids)) == {0, 1} and not test.env_ids.any()
    for part in (train.for_env(0), train.for_env(1), test):
        assert len(np.unique(part.episode_ids)) == N_PATIENTS
        assert part.terminated.sum() == N_PATIENTS
    assert probabilities.shape == (len(test), 2)
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0)
    assert len(suite.feature_names) == suite.obs_dim and suite.feature_names[0] == "gender@t-3"


def test_history_construction(cohorts):
    train = cohorts.train
    covariates = 4 * N_COVARIATES
    # next_obs is the window moved on by one hour ...
    np.testing.assert_array_equal(train.next_obs[:, : covariates - 47], train.obs[:, 47:covariates])
    # ... which is the next row's observation inside a stay, and a zero frame after the last row.
    inside = ~train.terminated
    np.testing.assert_array_equal(train.next_obs[inside], train.obs[1:][inside[:-1]])
    assert not train.next_obs[train.terminated][:, covariates - 47 :].any()
    # Zeros before admission: at hour t only the newest t + 1 frames can be non-zero.
    for t in range(3):
        rows = train.obs[train.timesteps == t]
        assert not rows[:, : (3 - t) * 47].any()
        assert rows[:, covariates - 47 : covariates].any(axis=1).all()
    # Timesteps count from 0 within each stay; the last row of a stay is the terminal one.
    starts = np.flatnonzero(train.timesteps == 0)
    assert np.array_equal(np.flatnonzero(train.terminated), np.r_[starts[1:] - 1, len(train) - 1])


def test_same_seed_same_cohorts(suite, cohorts):
    again = suite.cohorts(seed=0)
    assert_same(cohorts.train, again.train)
    assert_same(cohorts.test, again.test)
    np.testing.assert_array_equal(cohorts.test_probabilities, again.test_probabilities)
    other = suite.cohorts(seed=1)
    assert len(other.train) != len(cohorts.train) or not np.array_equal(other.train.obs, cohorts.train.obs)


def test_hospitals_are_independent(cohorts):
    first, second = cohorts.train.for_env(0), cohorts.train.for_env(1)
    n = min(len(first), len(second))
    assert not np.array_equal(first.obs[:n, :188], second.obs[:n, :188])


def test_patients_do_not_depend_on_spurious_options(suite, cohorts):
    changed = get_clinical_suite(n_patients=N_PATIENTS, train_p=(0.3, 0.4), test_p=0.5, otherwise="random")
    other = changed.cohorts(seed=0)
    np.testing.assert_array_equal(other.train.obs[:, :188], cohorts.train.obs[:, :188])
    np.testing.assert_array_equal(other.train.actions, cohorts.train.actions)


@pytest.mark.parametrize("otherwise", ["complement", "random"])
def test_spurious_agreement_matches_p(otherwise):
    suite = get_clinical_suite(n_patients=100, otherwise=otherwise)
    train, test, _ = suite.cohorts(seed=3)
    parts = [train.for_env(0), train.for_env(1), test]
    for part, p in zip(parts, (0.1, 0.2, 0.8), strict=True):
        spurious = part.obs[:, 188:]
        assert spurious.shape[1] == 20 and set(np.unique(spurious)) <= {0.0, 1.0}
        agree = spurious == part.actions[:, None]
        if otherwise == "complement":
            expected = p
        else:  # p, or an independent Bernoulli at the base rate r that agrees by chance
            r = part.actions.mean()
            expected = p + (1 - p) * (r * r + (1 - r) * (1 - r))
        assert abs(agree.mean() - expected) < binomial_bound(expected, agree.size)
    if otherwise == "random":
        # Disagreeing features are not complements: with the action 0 they are mostly 0 too.
        part = parts[0]
        assert spurious_ones_given_no_vaso(part) < 0.5


def spurious_ones_given_no_vaso(part):
    return part.obs[part.actions == 0, 188:].mean()


def test_vasopressor_base_rate_near_14_percent():
    train, test, probabilities = get_clinical_suite(n_patients=300).cohorts(seed=0)
    rate = np.concatenate([train.actions, test.actions]).mean()
    assert 0.10 < rate < 0.19
    assert abs(test.actions.mean() - probabilities[:, 1].mean()) < 0.04


def test_clinician_probabilities_are_informative(cohorts):
    from icil.evaluation.metrics import action_matching

    scores = action_matching(cohorts.test.actions, cohorts.test_probabilities)
    assert scores["auc"] > 0.7 and scores["acc"] > 0.8


def test_full_actions():
    suite = get_clinical_suite(n_patients=N_PATIENTS, action="full")
    train, test, probabilities = suite.cohorts(seed=0)
    assert train.n_actions == 25 and probabilities.shape == (len(test), 25)
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0)
    binary = get_clinical_suite(n_patients=N_PATIENTS).cohorts(seed=0)
    # Same patients; the binary action is the vasopressor part of the 25-action index.
    np.testing.assert_array_equal(vasopressor_given(train.actions), binary.train.actions)
    np.testing.assert_array_equal(train.obs, binary.train.obs)  # spurious target: vasopressor given
    np.testing.assert_allclose(
        probabilities[:, [a for a in range(25) if a % 5]].sum(axis=1), binary.test_probabilities[:, 1]
    )


def test_vasopressor_encoding():
    # a = 5 * fluid + vasopressor (icu-sepsis FlattenActionWrapper: action // 5, action % 5)
    assert vasopressor_given(np.array([0, 1, 4, 5, 10, 20, 24])).tolist() == [0, 1, 1, 0, 0, 0, 1]


def test_options_are_validated():
    with pytest.raises(IcilError, match="unknown option"):
        get_clinical_suite(n_hospitals=3)
    with pytest.raises(IcilError, match="action"):
        get_clinical_suite(action="fluids")
    with pytest.raises(IcilError, match="otherwise"):
        get_clinical_suite(otherwise="noise")
    with pytest.raises(IcilError, match=r"\[0, 1\]"):
        get_clinical_suite(test_p=1.5)
    with pytest.raises(IcilError, match="n_patients"):
        get_clinical_suite(n_patients=0)


def test_json_and_dataset_round_trip(tmp_path, suite, cohorts):
    assert clinical_suite_from_json(suite.to_json()) == suite
    saved = save_dataset(tmp_path / "icu", cohorts.train, suite.manifest(seed=0))
    assert_same(load_dataset(saved).transitions, cohorts.train)
