"""The pre-registered rule that chooses table 2's headline variant, and the record of a choice.

The first rule (``RULE_V1``) was written, and committed with the calibration grid, before any
ICIL number on these variants existed. Its condition 1 (an absolute 0.8 held-out AUC for
``covariates-only``) failed for every variant, as it must if it fails for one: ``covariates-only`` does
not see the spurious columns, so its AUC does not depend on the variant. ``RULE`` (version 2) states
condition 1 relative to the clinicians' ceiling instead; it was adopted after the calibration table
and before any ICIL number on these variants existed. No ICIL row enters either rule, and both
outcomes are written to ``rule.md`` and ``choice.json`` (``icil.experiments.run.calibration``).

``Variant``, ``Condition``, ``VariantCheck`` and ``Choice`` record any calibration's choice: the
control suites' (``icil.experiments.run.control_calibration``) too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import pandas as pd

BC, COVARIATES, SPURIOUS, CLINICIAN = "bc", "covariates-only", "spurious-only", "clinician"
ROWS = (BC, COVARIATES, SPURIOUS, CLINICIAN)
HELD_OUT, TRAIN = "held-out", "train"


@dataclass(frozen=True)
class VariantRule:
    """Which calibration variant table 2's headline uses. A variant qualifies when

    1. ``covariates-only`` reaches, in the held-out hospital, a mean AUC of at least
       ``min_covariates_auc`` and at least ``min_share_of_clinician`` times the clinicians' own
       (a method that ignored the spurious features perfectly would score well there);
    2. BC's mean held-out AUC is at least ``min_bc_gap`` below ``covariates-only``'s (the spurious
       features hurt a method that uses them: there is something to tell methods apart by);
    3. ``spurious-only`` does not predict the training action better than ``covariates-only``
       (mean AUC over the training hospitals): the covariates stay the better training signal.

    Among qualifying variants the largest BC gap wins; gaps equal at ``decimals`` (the precision
    reported) tie, and a tie goes to fewer spurious features, then to the variant name's order.
    """

    version: int = 2
    min_covariates_auc: float = 0.0
    min_share_of_clinician: float = 0.9
    min_bc_gap: float = 0.1
    decimals: int = 3

    def condition_1(self) -> str:
        parts = []
        if self.min_covariates_auc > 0:
            parts.append(f"a mean AUC of at least {self.min_covariates_auc}")
        if self.min_share_of_clinician > 0:
            parts.append(
                f"at least {self.min_share_of_clinician:.0%} of the clinicians' mean AUC (the ceiling)"
            )
        return f"`covariates-only` reaches {' and '.join(parts) or 'any AUC'} in the held-out hospital"

    def text(self) -> list[str]:
        """The rule in Markdown, as ``rule.md`` and docs/table2.md state it."""
        return [
            "A variant (spurious mechanism x number of features k) qualifies for the headline table 2 when:",
            "",
            f"1. {self.condition_1()};",
            f"2. BC's mean held-out AUC is at least {self.min_bc_gap} below `covariates-only`'s;",
            "3. `spurious-only` does not predict the training action better than `covariates-only` "
            "(mean AUC over the training hospitals, spurious-only <= covariates-only).",
            "",
            "Among qualifying variants the one with the largest BC gap (covariates-only minus BC, held-out "
            f"AUC) is chosen; gaps equal to {self.decimals} decimals tie, and a tie goes to fewer features, "
            "then to the variant's name in alphabetical order. Means are over runs (and hospitals); no ICIL "
            "number enters the rule.",
        ]


RULE_V1 = VariantRule(version=1, min_covariates_auc=0.8, min_share_of_clinician=0.0)
RULE = VariantRule()
AMENDMENT = (
    "Version 1 (committed with the calibration grid, before any table-2 number on these variants) "
    "asked for an absolute 0.8 in condition 1. The calibration found `covariates-only` at 0.782 in the "
    "held-out hospital, against the clinicians' 0.830: BC on the covariates of 2000 stays comes within "
    "0.05 of the Bayes-optimal predictor, and 0.8 was a guess made before the ceiling was measured. "
    "`covariates-only` does not see the spurious columns, so condition 1 holds for every variant or for "
    "none: the amendment cannot change which variant is chosen, only whether one is. Version 2 states "
    "condition 1 relative to the ceiling (90% of it; any share up to 94% gives the same choice) and "
    "keeps conditions 2 and 3 and the tie-break unchanged. It was adopted after the calibration table and "
    "before any ICIL number on these variants existed (the paper-reading table, complement-k20, fails "
    "condition 3 under both versions)."
)


@dataclass(frozen=True)
class Variant:
    """One calibration table: its label (folder), the grid's variant name, k and the suite options."""

    label: str
    name: str
    n_spurious: int
    suite_options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Condition:
    name: str
    passed: bool
    detail: str


@dataclass(frozen=True)
class VariantCheck:
    """The rule applied to one variant: the means it reads and each condition's outcome."""

    label: str
    n_spurious: int
    values: dict[str, float]
    conditions: list[Condition]

    @property
    def qualifies(self) -> bool:
        return all(c.passed for c in self.conditions)


@dataclass(frozen=True)
class Choice:
    """The chosen variant's label (None when no variant qualifies), why, and every variant's check."""

    chosen: str | None
    reason: str
    checks: list[VariantCheck]


# --------------------------------------------------------------------------- the rule


def choose_variant(frame: pd.DataFrame, rule: VariantRule = RULE) -> Choice:
    """Apply ``rule`` to calibration rows: columns ``variant`` (label), ``n_spurious``, ``method``,
    ``role`` (``held-out`` or ``train``), ``run`` and ``auc``; rows with a ``status`` other than ok
    are left out. Deterministic: the same table gives the same choice."""
    if "status" in frame:
        frame = frame[frame["status"] == "ok"]
    checks = [
        check_variant(label, part, rule)
        for label, part in sorted(frame.groupby("variant", sort=False), key=lambda item: item[0])
    ]
    qualifying = [c for c in checks if c.qualifies]
    if not qualifying:
        return none_qualifies(checks)
    ranked = sorted(
        qualifying, key=lambda c: (-round(c.values["bc_gap"], rule.decimals), c.n_spurious, c.label)
    )
    best = ranked[0]
    ties = [
        c.label
        for c in ranked[1:]
        if round(c.values["bc_gap"], rule.decimals) == round(best.values["bc_gap"], rule.decimals)
    ]
    reason = (
        f"{best.label} qualifies with the largest BC gap among {len(qualifying)} qualifying variant(s) "
        f"({', '.join(c.label for c in qualifying)}): covariates-only {best.values['covariates_heldout_auc']:.3f} "
        f"vs BC {best.values['bc_heldout_auc']:.3f} held-out AUC (gap {best.values['bc_gap']:.3f})"
    )
    if ties:
        reason += (
            f"; tied with {', '.join(ties)} at {rule.decimals} decimals, chosen for fewer features / name"
        )
    return Choice(best.label, reason, checks)


def none_qualifies(checks: list[VariantCheck]) -> Choice:
    """The choice where no variant qualifies, naming each variant's failed conditions."""
    failed = "; ".join(
        f"{c.label}: " + ", ".join(f"condition {x.name} ({x.detail})" for x in c.conditions if not x.passed)
        for c in checks
    )
    return Choice(None, f"no variant qualifies: {failed or 'no calibration rows'}", checks)


def check_variant(label: str, rows: pd.DataFrame, rule: VariantRule = RULE) -> VariantCheck:
    """The rule's three conditions on one variant's rows."""

    def mean_auc(method: str, role: str) -> float:
        part = rows[(rows["method"] == method) & (rows["role"] == role)]
        if part.empty:
            return math.nan
        return float(part.groupby("run")["auc"].mean().mean())  # per run over hospitals, then runs

    values = {
        "covariates_heldout_auc": mean_auc(COVARIATES, HELD_OUT),
        "bc_heldout_auc": mean_auc(BC, HELD_OUT),
        "covariates_train_auc": mean_auc(COVARIATES, TRAIN),
        "spurious_train_auc": mean_auc(SPURIOUS, TRAIN),
        "clinician_heldout_auc": mean_auc(CLINICIAN, HELD_OUT),
    }
    values["bc_gap"] = values["covariates_heldout_auc"] - values["bc_heldout_auc"]
    cov, gap = values["covariates_heldout_auc"], values["bc_gap"]
    spurious, cov_train = values["spurious_train_auc"], values["covariates_train_auc"]
    conditions = [
        _condition_1(cov, values["clinician_heldout_auc"], rule),
        Condition(
            "2",
            _holds(gap >= rule.min_bc_gap, gap),
            f"BC held-out AUC {fmt_mean(values['bc_heldout_auc'])}, gap {fmt_mean(gap)} "
            f"{'>=' if gap >= rule.min_bc_gap else '<'} {rule.min_bc_gap}",
        ),
        Condition(
            "3",
            _holds(spurious <= cov_train, spurious - cov_train),
            f"spurious-only training AUC {fmt_mean(spurious)} {'<=' if spurious <= cov_train else '>'} "
            f"covariates-only {fmt_mean(cov_train)}",
        ),
    ]
    n_spurious = int(rows["n_spurious"].iloc[0]) if len(rows) else 0
    return VariantCheck(label, n_spurious, values, conditions)


def _condition_1(cov: float, clinician: float, rule: VariantRule) -> Condition:
    """``covariates-only``'s held-out AUC against the absolute floor and the share of the ceiling."""
    floors = []
    if rule.min_covariates_auc > 0:
        floors.append((rule.min_covariates_auc, f"{rule.min_covariates_auc}"))
    if rule.min_share_of_clinician > 0:
        floor = rule.min_share_of_clinician * clinician
        share = f"{rule.min_share_of_clinician:.0%} of the clinicians' {fmt_mean(clinician)}"
        floors.append((floor, f"{share} = {fmt_mean(floor)}"))
    failed = [text for floor, text in floors if not (cov >= floor)]
    passed = not failed and all(math.isfinite(floor) for floor, _ in floors) and math.isfinite(cov)
    detail = f"covariates-only held-out AUC {fmt_mean(cov)} " + (
        f"< {', '.join(failed)}" if failed else ">= " + (", ".join(t for _, t in floors) or "any")
    )
    return Condition("1", passed, detail)


def _holds(test: bool, value: float) -> bool:
    """A condition on a missing or undefined mean (NaN: no rows, one class only) does not hold."""
    return bool(test) and math.isfinite(value)


def fmt_mean(value: float) -> str:
    return f"{value:.3f}" if math.isfinite(value) else "missing"
