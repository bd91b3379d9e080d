"""Clinical users' path: a long table in, per-site action matching out; and a tiny table 2."""

import pandas as pd

from icil.data.store import load_dataset
from icil.envs.sepsis_mdp import COVARIATE_NAMES
from icil.experiments.report.figures import report_directory
from icil.experiments.run.runner import run_grid
from icil.experiments.spec.grid import load_grid
from icil.suites.clinical import get_clinical_suite
from in_process import run_icil


def test_table_to_policy_to_per_site_metrics(tmp_path, capsys):
    suite = get_clinical_suite(n_patients=60)
    cohorts = suite.cohorts(0)
    table = tmp_path / "stays.csv"
    suite.to_table(cohorts, table)
    out = tmp_path / "data"
    done = run_icil(
        capsys,
        "collect", "--from-table", str(table), "--covariates", ",".join(COVARIATE_NAMES),
        "--current-prefix", "spurious_", "--test-site", "hospital-3", "--out", str(out),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "none excluded" in done.stdout
    train = load_dataset(out / "train").transitions
    assert train.env_names == ("hospital-1", "hospital-2") and train.obs_dim == 47 * 4 + 20
    assert len(train) == len(cohorts.train)
    done = run_icil(
        capsys,
        "train",
        "--method",
        "bc",
        "--data",
        str(out / "train"),
        "--seeds",
        "2",
        "--steps",
        "50",
        "--out",
        str(tmp_path / "p"),
    )
    assert done.returncode == 0, done.stderr
    done = run_icil(capsys, "evaluate", "--policy", str(tmp_path / "p"), "--data", str(out / "test"))
    assert done.returncode == 0, done.stderr
    scores = pd.read_csv(tmp_path / "p" / "action_matching.csv")
    assert list(scores["env"]) == ["hospital-3", "hospital-3"]
    assert scores[["acc", "auc", "apr"]].apply(lambda c: c.between(0, 1)).all().all()


def test_missing_table_is_one_line(tmp_path, capsys):
    done = run_icil(
        capsys, "collect", "--from-table", str(tmp_path / "none.csv"), "--out", str(tmp_path / "d")
    )
    assert (
        done.returncode == 2 and "none.csv: file not found" in done.stderr and "Traceback" not in done.stderr
    )


def test_tiny_table2_with_the_clinicians_ceiling(tmp_path):
    grid = load_grid("table2-paper", methods=["bc", "clinician"], n_traj=[40], runs=2, steps=30)
    (path,) = run_grid(grid, tmp_path)
    frame = pd.read_csv(path)
    assert (frame["status"] == "ok").all()
    bc = frame[frame["method"] == "bc"]
    assert sorted(set(bc["env"])) == ["hospital-1", "hospital-2", "hospital-3"] and len(bc) == 6
    ceiling = frame[frame["method"] == "clinician"]
    assert list(ceiling["env"]) == ["hospital-3"] * 2 and (ceiling["auc"] > 0.6).all()
    written = report_directory(tmp_path)
    assert any(p.name == "table2-paper_icu-hospitals.png" for p in written)
    assert "| Clinicians (ceiling) |" in (path.parent / "report.md").read_text()
