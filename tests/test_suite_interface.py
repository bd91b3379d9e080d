"""The one suite interface: every family's suite offers it, ``make_suite`` and ``suite_from_json``
build any of them and refuse bad names and options in one line, and demonstrations are the data
the rest of icil trains on."""

from __future__ import annotations

import numpy as np
import pytest

from icil.engine.training import fit
from icil.errors import IcilError
from icil.evaluation.rollouts import evaluate_returns
from icil.methods import build_method
from icil.methods.method import DataSpec
from icil.policy.trained import from_fit
from icil.suites.clinical import ClinicalSuite
from icil.suites.control import ControlSuite
from icil.suites.pixels import PixelSuite
from icil.suites.suite import SUITE_FAMILIES, Suite, make_suite, suite_family, suite_from_json

ONE_OF_EACH = {
    "cartpole": {"n_spurious": 2, "noise_std": 0.1, "test_laws": [{"name": "flip", "fixed": [-1, -1]}]},
    "beamrider": {"max_steps": 50},
    "icu-hospitals": {"n_patients": 30, "n_spurious": 4},
}


@pytest.fixture(scope="module")
def trained_bc_policy(cartpole_data, cartpole_suite):
    bc = build_method("bc", DataSpec.of(cartpole_data), {"steps": 2})
    return from_fit(bc, fit(bc, [cartpole_data], seeds=[0]).state, (0,), {"suite": cartpole_suite.to_json()})


@pytest.mark.parametrize("name", ONE_OF_EACH)
def test_every_family_offers_the_interface_and_reads_back_its_description(name):
    suite = make_suite(name, **ONE_OF_EACH[name])
    assert isinstance(suite, Suite) and suite.family == SUITE_FAMILIES[name] == suite_family(name)
    assert suite.env_names == (*suite.train_env_names, *suite.test_env_names)
    assert suite.n_actions >= 2 and suite.test_env_names
    assert suite_from_json(suite.to_json()) == suite


def test_the_registry_builds_each_familys_class_with_its_options():
    control = make_suite("cartpole", **ONE_OF_EACH["cartpole"])
    assert isinstance(control, ControlSuite) and control.n_spurious == 2 and control.noise_std == 0.1
    assert control.test_env_names == ("test", "test-flip")
    assert isinstance(make_suite("beamrider", max_steps=50), PixelSuite)
    clinical = make_suite("icu-hospitals", n_patients=30)
    assert isinstance(clinical, ClinicalSuite) and clinical.test_env_names == ("hospital-3",)
    assert set(SUITE_FAMILIES) == {"cartpole", "acrobot", "lunarlander", "beamrider", "icu-hospitals"}


@pytest.mark.parametrize(
    ("name", "options", "message"),
    [
        (
            "pong",
            {},
            "unknown suite 'pong'; choose one of: cartpole, acrobot, lunarlander, beamrider, icu-hospitals",
        ),
        (
            "cartpole",
            {"noise": 0.1},
            r"suite cartpole: unknown suite option\(s\) \['noise'\]; a control suite takes",
        ),
        ("cartpole", {"noise_std": [0.1, 0.2]}, "suite cartpole: suite option 'noise_std' takes one value"),
        (
            "beamrider",
            {"n_spurious": 3},
            r"unknown suite option\(s\) \['n_spurious'\]; a pixel suite takes max_steps",
        ),
        ("icu-hospitals", {"stride": 2}, "unknown option.* stride for suite icu-hospitals"),
    ],
)
def test_a_bad_name_or_option_is_refused_in_one_line(name, options, message):
    with pytest.raises(IcilError, match=message) as error:
        make_suite(name, **options)
    assert "\n" not in str(error.value)


def test_a_stored_description_must_name_a_known_suite_and_the_suites_cameras():
    with pytest.raises(IcilError, match="unknown suite 'None'"):
        suite_from_json({"n_spurious": 3})
    turned = {**PixelSuite().to_json(), "cameras": {"train0": 5.0, "train1": -5.0, "test": 0.0}}
    with pytest.raises(IcilError, match="has cameras"):
        suite_from_json(turned)


def test_control_demonstrations_come_from_every_training_environment_and_repeat_by_seed():
    suite = make_suite("cartpole", train_factors=[1.0, 2.0, 3.0])
    data = suite.demonstrations(1, seed=4)
    assert data.env_names == suite.train_env_names == ("train0", "train1", "train2")
    assert all(count > 0 for count in data.env_counts())
    np.testing.assert_array_equal(data.obs, suite.demonstrations(1, seed=4).obs)
    assert not np.array_equal(data.obs[:5], suite.demonstrations(1, seed=5).obs[:5])


def test_clinical_demonstrations_are_the_training_hospitals_of_the_seeds_cohorts():
    suite = make_suite("icu-hospitals", n_patients=20, n_spurious=4)
    train = suite.cohorts(3).train
    same = suite.demonstrations(20, seed=3)
    np.testing.assert_array_equal(same.obs, train.obs)
    np.testing.assert_array_equal(same.actions, train.actions)
    fewer = suite.demonstrations(5, seed=3)
    assert fewer.env_names == suite.train_env_names
    assert len(set(zip(fewer.env_ids, fewer.episode_ids, strict=True))) == 2 * 5


def test_returns_are_refused_where_a_suite_has_none_and_an_unknown_environment_before_any_episode(
    trained_bc_policy,
):
    clinical = make_suite("icu-hospitals", n_patients=20)
    with pytest.raises(IcilError, match="scored by action matching"):
        clinical.normalize(1.0)
    with pytest.raises(IcilError, match="has no returns"):
        evaluate_returns(trained_bc_policy, clinical, clinical.env_names, episodes=1)
    with pytest.raises(IcilError, match="suite cartpole has no environment 'train7'; choose train0"):
        evaluate_returns(trained_bc_policy, make_suite("cartpole"), ["test", "train7"], episodes=1)


def test_collecting_names_where_a_clinical_suites_data_come_from(tmp_path):
    import icil

    with pytest.raises(IcilError, match=r"suite icu-hospitals has no expert to record: .*cohorts\(seed\)"):
        icil.collect("icu-hospitals", 5, n_spurious=3, out=tmp_path / "data")
    with pytest.raises(IcilError, match="has no expert to record"):
        icil.collect(make_suite("icu-hospitals", n_patients=5), 5)
    assert not (tmp_path / "data").exists()  # refused before anything is written
