"""Calibration of the control suites' spurious features: the pre-registered choice of each suite's
benchmark variant.

With the paper's construction only CartPole shows spurious damage: on Acrobot and LunarLander BC
loses at most 0.04 from training to test (``results/diagnosis``), so nothing is left for an
invariant method to repair. ``icil reproduce calibration --suite S`` runs BC and the two reference
rows on each variant of the suite (the noise scale on the copied causal dimensions, which
dimensions are copied), with the paper's configs; this module reads those tables, applies ``RULE``
and writes, in ``calibration/<suite>/``:

- ``calibration.md``: variant x row x environment, mean ± s.e. of the normalized return over runs;
- ``rule.md``: the rule, each variant's conditions and the choice;
- ``choice.json``: the same as data; the ``calibrated`` grid reads its variant from it.

``RULE`` was written, and committed with the calibration grids, before any number of ICIL or of a
baseline other than BC on these variants existed. It reads BC and the references only, in the
paper's test law (``test``); no other test law enters it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from icil.errors import IcilError
from icil.experiments.results.results_table import read_results
from icil.experiments.run.calibration import CHOICE_FILE, REPORT_FILE, RULE_FILE, choice_json, variant_of
from icil.experiments.spec.variant_rule import Choice, Condition, Variant, VariantCheck, none_qualifies
from icil.io import atomic_write

CALIBRATION = "calibration"
BC, CAUSAL, SPURIOUS = "bc", "causal-only", "spurious-only"
ROWS = (BC, CAUSAL, SPURIOUS)
TRAIN, TEST = "train0", "test"


@dataclass(frozen=True)
class ControlRule:
    """Which variant of a control suite the calibrated benchmark uses. A variant qualifies when

    1. ``causal-only`` (BC without the copies and the identifier, the best invariant predictor of
       these inputs) reaches a mean normalized test return of at least ``min_causal_test``;
    2. BC's damage, the paired mean over runs of train0 minus test normalized return, is at least
       ``min_bc_damage`` and above ``min_damage_se`` standard errors (the spurious copies hurt a
       method that uses them);
    3. ``spurious-only`` (BC on the copies and the identifier alone) reaches a mean normalized
       return of at least ``min_spurious_train`` in train0 (the copies predict the action there).

    Among qualifying variants the largest BC damage wins; damages equal at ``decimals`` tie, and a
    tie goes to the smaller noise scale, then to the variant name's order.
    """

    version: int = 1
    min_causal_test: float = 0.8
    min_bc_damage: float = 0.5
    min_damage_se: float = 2.0
    min_spurious_train: float = 0.8
    decimals: int = 2

    def text(self) -> list[str]:
        """The rule in Markdown, as ``rule.md`` and the docs state it."""
        return [
            "A variant (noise scale on the copied causal dimensions, copied dimensions) qualifies when:",
            "",
            f"1. `causal-only` reaches a mean normalized test return of at least {self.min_causal_test};",
            f"2. BC's damage (train0 minus test normalized return, paired over runs) is at least "
            f"{self.min_bc_damage} and above {self.min_damage_se:g} standard errors;",
            f"3. `spurious-only` reaches a mean normalized return of at least {self.min_spurious_train} "
            "in train0.",
            "",
            "Among qualifying variants the largest BC damage wins; damages equal to "
            f"{self.decimals} decimals tie, and a tie goes to the smaller noise scale, then to the "
            "variant's name in alphabetical order. Only BC and the two references enter the rule, in the "
            "paper's test law (`test`).",
        ]


RULE = ControlRule()


def check_variant(label: str, rows: pd.DataFrame, rule: ControlRule = RULE) -> VariantCheck:
    """The rule's three conditions on one variant's rows (``method``, ``env``, ``run``,
    ``normalized_return``)."""
    values = {
        "causal_test": _mean(rows, CAUSAL, TEST),
        "bc_train0": _mean(rows, BC, TRAIN),
        "bc_test": _mean(rows, BC, TEST),
        "spurious_train0": _mean(rows, SPURIOUS, TRAIN),
    }
    values["bc_damage"], values["bc_damage_se"] = bc_damage(rows)
    damage, se = values["bc_damage"], values["bc_damage_se"]
    big_enough = damage >= rule.min_bc_damage and damage > rule.min_damage_se * se
    conditions = [
        _at_least(
            "1",
            f"causal-only test {_fmt(values['causal_test'])}",
            values["causal_test"],
            rule.min_causal_test,
        ),
        Condition(
            "2",
            bool(big_enough) and math.isfinite(damage) and math.isfinite(se),
            f"BC damage {_fmt(damage)} ± {_fmt(se)} s.e. (train0 {_fmt(values['bc_train0'])}, "
            f"test {_fmt(values['bc_test'])})",
        ),
        _at_least(
            "3",
            f"spurious-only train0 {_fmt(values['spurious_train0'])}",
            values["spurious_train0"],
            rule.min_spurious_train,
        ),
    ]
    n_spurious = int(rows["n_spurious"].iloc[0]) if len(rows) else 0
    return VariantCheck(label, n_spurious, values, conditions)


def _mean(rows: pd.DataFrame, method: str, env: str) -> float:
    part = rows[(rows["method"] == method) & (rows["env"] == env)]
    return float(part["normalized_return"].mean()) if len(part) else math.nan


def bc_damage(rows: pd.DataFrame) -> tuple[float, float]:
    """BC's mean train0-minus-test normalized return over the runs that have both, and its s.e."""
    bc = rows[rows["method"] == BC].pivot_table(index="run", columns="env", values="normalized_return")
    if TRAIN not in bc or TEST not in bc:
        return math.nan, math.nan
    gaps = (bc[TRAIN] - bc[TEST]).dropna()
    if len(gaps) < 2:
        return (float(gaps.mean()) if len(gaps) else math.nan), math.nan
    return float(gaps.mean()), float(gaps.std(ddof=1) / math.sqrt(len(gaps)))


def _at_least(name: str, what: str, value: float, floor: float) -> Condition:
    passed = math.isfinite(value) and value >= floor
    return Condition(name, passed, f"{what} {'>=' if passed else '<'} {floor}")


def _fmt(value: float) -> str:
    return f"{value:.3f}" if math.isfinite(value) else "missing"


def choose_variant(frame: pd.DataFrame, variants: dict[str, Variant], rule: ControlRule = RULE) -> Choice:
    """Apply ``rule`` to calibration rows with a ``variant`` column (rows whose status is not ok are
    left out). Deterministic: the same table gives the same choice."""
    if "status" in frame:
        frame = frame[frame["status"] == "ok"]
    checks = [check_variant(label, part, rule) for label, part in sorted(frame.groupby("variant"))]
    qualifying = [c for c in checks if c.qualifies]
    if not qualifying:
        return none_qualifies(checks)

    def rank(check: VariantCheck) -> tuple:
        noise = variants[check.label].suite_options.get("noise_std", 0.001) if check.label in variants else 0
        return (-round(check.values["bc_damage"], rule.decimals), noise, check.label)

    best, *others = sorted(qualifying, key=rank)
    ties = [c.label for c in others if rank(c)[0] == rank(best)[0]]
    reason = (
        f"{best.label} qualifies with the largest BC damage among {len(qualifying)} qualifying variant(s) "
        f"({', '.join(c.label for c in qualifying)}): BC damage {best.values['bc_damage']:.3f} ± "
        f"{best.values['bc_damage_se']:.3f}, causal-only test {best.values['causal_test']:.3f}, "
        f"spurious-only train0 {best.values['spurious_train0']:.3f}"
    )
    if ties:
        reason += (
            f"; tied with {', '.join(ties)} at {rule.decimals} decimals, chosen for the smaller noise / name"
        )
    return Choice(best.label, reason, checks)


def load_calibration(root: Path) -> tuple[pd.DataFrame, dict[str, Variant]]:
    """Every variant table under ``root`` (``OUT/calibration/<suite>``: ``<variant>-k<k>/<suite>/``)
    as one frame with a ``variant`` column, and each variant's description (its ``configs.json``)."""
    tables = sorted(Path(root).glob("*/*/results.csv"))
    if not tables:
        raise IcilError(
            f"{root}: no calibration tables (<variant>-k<k>/<suite>/results.csv); "
            f"run 'icil reproduce {CALIBRATION} --suite {Path(root).name}'"
        )
    frames, variants = [], {}
    for table in tables:
        label = table.parent.parent.name
        variants[label] = variant_of(table, label)[0]
        frames.append(read_results(table).assign(variant=label))
    return pd.concat(frames, ignore_index=True), variants


def write_calibration(root: Path, rule: ControlRule = RULE) -> list[Path]:
    """Read the calibration tables under ``root``, choose under ``rule``, and write
    ``calibration.md``, ``rule.md`` and ``choice.json`` there; returns the files written."""
    root = Path(root)
    frame, variants = load_calibration(root)
    choice = choose_variant(frame, variants, rule)
    written = []
    for name, text in (
        (REPORT_FILE, "\n".join(calibration_table(frame, variants, root.name)) + "\n"),
        (RULE_FILE, "\n".join(rule_report(choice, rule, root.name)) + "\n"),
        (CHOICE_FILE, json.dumps(choice_json(choice, variants, rule), indent=2) + "\n"),
    ):
        atomic_write(root / name, text.encode())
        written.append(root / name)
    return written


def calibration_table(frame: pd.DataFrame, variants: dict[str, Variant], suite: str) -> list[str]:
    """Markdown: variant x row x environment, mean ± s.e. of the normalized return over runs."""
    ok = frame[frame["status"] == "ok"]
    lines = [
        f"# Calibration of {suite}'s spurious features",
        "",
        "Normalized return, mean ± s.e. over runs, with the paper's configs. `causal-only` is BC without",
        "the copies and the identifier, `spurious-only` BC on them alone.",
        "",
        "| variant | noise_std | copied | k | row | env | runs | normalized return |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label in sorted(variants):
        options = variants[label].suite_options
        copied = options.get("copied")
        for method in ROWS:
            for env in (TRAIN, TEST):
                rows = ok[(ok["variant"] == label) & (ok["method"] == method) & (ok["env"] == env)]
                if rows.empty:
                    continue
                values = rows["normalized_return"]
                se = values.std(ddof=1) / math.sqrt(len(values)) if len(values) > 1 else math.nan
                lines.append(
                    f"| {label} | {options.get('noise_std', 0.001):g} | "
                    f"{'last 3' if copied is None else ' '.join(map(str, copied))} | "
                    f"{variants[label].n_spurious} | {method} | {env} | {len(values)} | "
                    f"{values.mean():.3f} ± {_fmt(se)} |"
                )
    failed = frame[frame["status"] != "ok"]
    if not failed.empty:
        lines += ["", f"Failed cells: {', '.join(sorted(set(failed['variant'] + ' ' + failed['method'])))}"]
    return lines


def rule_report(choice: Choice, rule: ControlRule, suite: str) -> list[str]:
    """``rule.md``: the pre-registered rule, each variant's conditions and the choice."""
    lines = [
        f"# {suite}: the pre-registered choice of the calibrated variant",
        "",
        f"## Rule (version {rule.version})",
        "",
        *rule.text(),
        "",
        "## Outcome",
        "",
        "| variant | causal-only test | BC train0 | BC test | BC damage ± s.e. | spurious-only train0 "
        "| 1 | 2 | 3 | qualifies |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for check in choice.checks:
        v = check.values
        marks = " | ".join("yes" if c.passed else "no" for c in check.conditions)
        lines.append(
            f"| {check.label} | {_fmt(v['causal_test'])} | {_fmt(v['bc_train0'])} | {_fmt(v['bc_test'])} | "
            f"{_fmt(v['bc_damage'])} ± {_fmt(v['bc_damage_se'])} | {_fmt(v['spurious_train0'])} | {marks} | "
            f"{'yes' if check.qualifies else 'no'} |"
        )
    verdict = f"**Chosen: {choice.chosen}.**" if choice.chosen else "**No variant qualifies.**"
    return [*lines, "", verdict, "", choice.reason, ""]
