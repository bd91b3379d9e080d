"""The decomposition report (issue 10, item 3) and the eigenvector test factors it uses."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from icil.errors import IcilError
from icil.experiments.run.diagnosis import (
    VARIANTS,
    DiagnosisSettings,
    run_diagnosis,
    spurious_damage,
    verdicts,
)
from icil.suites.control import get_suite, suite_from_json


def test_eigenvector_test_factors_are_the_official_codes_with_the_paper_identifier():
    paper = get_suite("cartpole", test_factors="eigenvectors").test_env(4)
    official = get_suite("cartpole", protocol="official").test_env(4)
    np.testing.assert_array_equal(paper.factors, official.factors)
    assert paper.factors.shape == (3, 3)
    np.testing.assert_allclose(paper.factors.T @ paper.factors, np.eye(3), atol=1e-10)  # orthonormal
    assert (paper.id_value, official.id_value) == (2.0, 3.0)
    # the training environments are the paper's either way
    eigen, uniform = get_suite("acrobot", test_factors="eigenvectors"), get_suite("acrobot")
    assert [e.to_json() for e in eigen.train_envs()] == [e.to_json() for e in uniform.train_envs()]


def test_test_factors_are_validated_and_round_trip():
    with pytest.raises(IcilError, match="unknown test_factors 'gaussian'"):
        get_suite("cartpole", test_factors="gaussian")
    with pytest.raises(IcilError, match="mix 3 spurious variables"):
        get_suite("lunarlander", n_spurious=5, test_factors="eigenvectors")
    suite = get_suite("lunarlander", test_factors="eigenvectors", include_id=False)
    assert suite_from_json(suite.to_json()) == suite
    # a suite stored before the field existed reads back unchanged, and the default is not written
    assert "test_factors" not in get_suite("cartpole").to_json()
    assert (
        suite_from_json(get_suite("cartpole", protocol="official").to_json()).test_factors == "eigenvectors"
    )


def _synthetic(bc_train: list[float], bc_test: list[float], icil_test: list[float]) -> pd.DataFrame:
    rows = []
    for run, (train, test, icil) in enumerate(zip(bc_train, bc_test, icil_test, strict=True)):
        rows += [
            {
                "suite": "cartpole",
                "variant": "id_uniform",
                "method": "bc",
                "run": run,
                "env": "train0",
                "normalized_return": train,
            },
            {
                "suite": "cartpole",
                "variant": "id_uniform",
                "method": "bc",
                "run": run,
                "env": "test",
                "normalized_return": test,
            },
            {
                "suite": "cartpole",
                "variant": "id_uniform",
                "method": "icil",
                "run": run,
                "env": "train0",
                "normalized_return": 1.0,
            },
            {
                "suite": "cartpole",
                "variant": "id_uniform",
                "method": "icil",
                "run": run,
                "env": "test",
                "normalized_return": icil,
            },
        ]
    return pd.DataFrame(rows)


def test_damage_is_bcs_paired_gap_and_says_whether_methods_can_be_told_apart():
    hurt = spurious_damage(_synthetic([1.0, 1.0, 1.0], [0.2, 0.3, 0.4], [0.9, 0.8, 0.7])).iloc[0]
    assert hurt["damage"] == pytest.approx(0.7)
    assert hurt["damage_sem"] == pytest.approx(0.1 / np.sqrt(3))
    assert bool(hurt["can_tell_apart"])
    assert hurt["icil_minus_bc"] == pytest.approx(0.5)

    unhurt = spurious_damage(_synthetic([1.0, 0.98, 1.0], [0.97, 1.0, 0.99], [0.9, 0.9, 0.9]))
    assert not bool(unhurt.iloc[0]["can_tell_apart"])
    assert "cannot tell methods apart" in verdicts(unhurt)[0]
    # a large mean gap that is mostly noise is not enough either
    noisy = spurious_damage(_synthetic([1.0, 1.0, 1.0], [1.0, 1.0, -0.2], [0.5, 0.5, 0.5]))
    assert noisy.iloc[0]["damage"] == pytest.approx(0.4)
    assert not bool(noisy.iloc[0]["can_tell_apart"])


def test_a_tiny_decomposition_runs_resumes_and_refuses_other_settings(tmp_path):
    settings = DiagnosisSettings(n_traj=1, runs=2, steps=30, episodes=2)
    results = run_diagnosis(tmp_path, suites=["cartpole"], methods=["bc"], settings=settings)
    assert list(dict.fromkeys(results["variant"])) == [v.name for v in VARIANTS]
    assert len(results) == len(VARIANTS) * 2 * 2  # variants x runs x (train0, test)
    assert results["normalized_return"].notna().all()
    # without the identifier the policy sees one column fewer, and the test factors differ by variant
    assert set(results.loc[results["variant"].str.startswith("no-id"), "include_id"]) == {False}
    for name in ("results.csv", "damage.csv", "decomposition.csv", "report.md", "decomposition.png"):
        assert (tmp_path / name).stat().st_size > 0
    report = (tmp_path / "report.md").read_text()
    assert "| cartpole | no-id_eigen |" in report

    cell = tmp_path / "cells" / "cartpole_id_uniform_bc.csv"
    before = cell.stat().st_mtime_ns
    again = run_diagnosis(tmp_path, suites=["cartpole"], methods=["bc"], settings=settings)
    assert cell.stat().st_mtime_ns == before  # resumed: nothing retrained
    pd.testing.assert_frame_equal(again, results)

    with pytest.raises(IcilError, match="records settings"):
        run_diagnosis(tmp_path, suites=["cartpole"], methods=["bc"], settings=DiagnosisSettings(1, 3, 30, 2))
    with pytest.raises(IcilError, match="unknown method"):
        run_diagnosis(tmp_path, suites=["cartpole"], methods=["gail"], settings=settings)
