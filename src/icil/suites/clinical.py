"""The ``icu-hospitals`` clinical suite (paper section 5.2, appendix E) on the ICU-Sepsis MDP.

The patients' stays, their covariates and the clinicians' actions come from the ICU-Sepsis MDP
(``icil.envs.sepsis_mdp``). Actions: the default binary action is "vasopressor given" (base rate about
14% of hours); ``action="full"`` keeps the 25 actions.

Each hospital holds ``n_patients`` stays sampled under the clinicians' policy with its own seed
(``SeedSequence([seed, hospital])``; trajectories and spurious features use separate streams, so
changing ``p`` leaves the patients unchanged). One MDP step is one time unit (a 4-hour block in the
source data, an "hour" in the paper's wording). The observation at step t is

    [covariates(t-3), covariates(t-2), covariates(t-1), covariates(t), spurious(t)]

(steps before admission are zeros; 4 x 47 + 20 = 208 dimensions). The paper's sentence on how the
spurious features are drawn reads several ways; ``spurious_mechanism`` names each (``p_e`` is hospital
e's agreement probability):

- ``complement`` (the default, the set-up so far): feature j at step t equals the spurious target of
  the clinician's action with probability ``p_e``, independently for each feature, and otherwise its
  complement;
- ``random``: equal to the target with probability ``p_e``, otherwise an independent Bernoulli draw at
  the hospital's base rate of the target;
- ``shared``: one ``complement`` draw per step, copied into all k features (the information of one
  feature, however many columns carry it).

The target is the binary action itself, and the vasopressor indicator when ``action="full"`` (so the
same features mislead both set-ups). Stored suites that name the old option ``otherwise``
(complement | random) read as the same mechanism.
``next_obs`` is the observation at step t+1; at the end of a stay (death or discharge) it is the window
shifted by one with a zero frame and zero spurious features, and ``terminated`` is true. This is exactly
the history construction of :func:`icil.data.tabular.history.history_observations`, so writing cohorts out with
:func:`icil.data.tabular.to_table.transitions_to_table` and reading them back gives identical ``Transitions``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np

from icil.data.transitions import Transitions
from icil.envs.sepsis_mdp import (
    COVARIATE_NAMES,
    N_COVARIATES,
    N_FULL_ACTIONS,
    SepsisMDP,
    load_sepsis_mdp,
    sample_stays,
    vasopressor_given,
)
from icil.errors import IcilError

SUITE_NAME = "icu-hospitals"
ACTIONS = ("vasopressor", "full")
SPURIOUS_MECHANISMS = ("complement", "random", "shared")
LEGACY_OTHERWISE = ("complement", "random")
"""Values of the option ``otherwise`` that suites stored before ``spurious_mechanism`` carry."""
COLUMN_SUBSETS = ("covariates", "spurious")


class ClinicalCohorts(NamedTuple):
    """The training hospitals (env ids 0..), the test hospital, and the clinicians' probabilities.

    ``test_probabilities[i]`` is the clinicians' action distribution in the state behind ``test[i]``
    (shape ``(len(test), n_actions)``): the Bayes-optimal predictor, the ceiling of table 2.
    """

    train: Transitions
    test: Transitions
    test_probabilities: np.ndarray


@dataclass(frozen=True)
class ClinicalSuite:
    """Hospitals simulated from ICU-Sepsis; the training hospitals differ only in their spurious features."""

    name: str = SUITE_NAME
    n_patients: int = 2000
    history: int = 4
    n_spurious: int = 20
    train_p: tuple[float, ...] = (0.1, 0.2)
    test_p: float = 0.8
    action: str = "vasopressor"
    spurious_mechanism: str = "complement"
    family: ClassVar[str] = "clinical"

    def __post_init__(self) -> None:
        object.__setattr__(self, "train_p", tuple(float(p) for p in np.atleast_1d(self.train_p)))
        object.__setattr__(self, "test_p", float(self.test_p))
        if self.name != SUITE_NAME:
            raise IcilError(f"unknown clinical suite '{self.name}'; the clinical suite is '{SUITE_NAME}'")
        for option, value, low in (("n_patients", self.n_patients, 1), ("history", self.history, 1)):
            if int(value) != value or value < low:
                raise IcilError(f"suite {self.name}: {option} must be an integer >= {low}, got {value}")
        if int(self.n_spurious) != self.n_spurious or self.n_spurious < 0:
            raise IcilError(
                f"suite {self.name}: n_spurious must be a non-negative integer, got {self.n_spurious}"
            )
        if not self.train_p:
            raise IcilError(f"suite {self.name}: train_p needs one probability per training hospital")
        for p in (*self.train_p, self.test_p):
            if not 0.0 <= p <= 1.0:
                raise IcilError(
                    f"suite {self.name}: spurious agreement probabilities must be in [0, 1], got {p}"
                )
        if self.action not in ACTIONS:
            raise IcilError(
                f"suite {self.name}: unknown action '{self.action}'; choose one of: {', '.join(ACTIONS)}"
            )
        if self.spurious_mechanism not in SPURIOUS_MECHANISMS:
            raise IcilError(
                f"suite {self.name}: unknown spurious_mechanism '{self.spurious_mechanism}'; "
                f"choose one of: {', '.join(SPURIOUS_MECHANISMS)}"
            )

    @property
    def train_env_names(self) -> tuple[str, ...]:
        return tuple(f"hospital-{index + 1}" for index in range(len(self.train_p)))

    @property
    def test_env_name(self) -> str:
        return f"hospital-{len(self.train_p) + 1}"

    @property
    def test_env_names(self) -> tuple[str, ...]:
        return (self.test_env_name,)

    @property
    def env_names(self) -> tuple[str, ...]:
        return (*self.train_env_names, self.test_env_name)

    @property
    def p(self) -> dict[str, float]:
        """Spurious agreement probability of each hospital."""
        return dict(zip(self.env_names, (*self.train_p, self.test_p), strict=True))

    @property
    def n_actions(self) -> int:
        return 2 if self.action == "vasopressor" else N_FULL_ACTIONS

    @property
    def obs_dim(self) -> int:
        return self.history * N_COVARIATES + self.n_spurious

    @property
    def covariate_names(self) -> tuple[str, ...]:
        return COVARIATE_NAMES

    @property
    def spurious_names(self) -> tuple[str, ...]:
        return tuple(f"spurious_{j:02d}" for j in range(self.n_spurious))

    def feature_columns(self, subset: str) -> np.ndarray:
        """Indices of the observation columns of ``subset``: ``covariates`` (every lag) or ``spurious``."""
        n_covariates = self.history * N_COVARIATES
        if subset == "covariates":
            return np.arange(n_covariates)
        if subset == "spurious":
            return np.arange(n_covariates, self.obs_dim)
        raise IcilError(f"unknown column subset '{subset}'; choose one of: {', '.join(COLUMN_SUBSETS)}")

    @property
    def feature_names(self) -> tuple[str, ...]:
        """Name of each observation dimension: ``HR@t-3`` ... ``HR@t``, then the spurious features."""
        lags = [f"t-{lag}" if lag else "t" for lag in range(self.history - 1, -1, -1)]
        return (*(f"{name}@{lag}" for lag in lags for name in COVARIATE_NAMES), *self.spurious_names)

    def cohorts(self, seed: int) -> ClinicalCohorts:
        """The training hospitals pooled (env ids 0, 1, ...), the test hospital, and the clinicians'
        action probabilities for each test transition. The same seed gives the same cohorts."""
        mdp = load_sepsis_mdp()
        train = self._training_hospitals(mdp, seed)
        test, probabilities = self._hospital(
            mdp, seed, len(self.train_p), self.test_env_name, (self.test_env_name,)
        )
        return ClinicalCohorts(train, test, probabilities)

    def demonstrations(self, n_traj: int, seed: int) -> Transitions:
        """The clinicians' stays in the training hospitals of ``seed``'s cohorts, ``n_traj``
        patients per hospital (``cohorts(seed).train`` where ``n_traj`` is ``n_patients``)."""
        suite = self if n_traj == self.n_patients else replace(self, n_patients=n_traj)
        return suite._training_hospitals(load_sepsis_mdp(), seed)

    def _training_hospitals(self, mdp: SepsisMDP, seed: int) -> Transitions:
        parts = [
            self._hospital(mdp, seed, index, name, self.train_env_names)[0]
            for index, name in enumerate(self.train_env_names)
        ]
        return Transitions.concatenate(parts)

    def normalize(self, returns: np.ndarray | float) -> np.ndarray | float:
        """Refused: the hospitals are scored by action matching, there are no returns."""
        raise IcilError(f"suite {self.name} is scored by action matching (ACC, AUC, APR); it has no returns")

    def clinician_probabilities(self, states: np.ndarray) -> np.ndarray:
        """The clinicians' distribution over this suite's actions in ``states``: ``(n, n_actions)``."""
        policy = load_sepsis_mdp().policy[np.asarray(states)]
        if self.action == "full":
            return policy.copy()
        vaso = policy[:, vasopressor_given(np.arange(N_FULL_ACTIONS)).astype(bool)].sum(axis=1)
        vaso = np.clip(vaso, 0.0, 1.0)
        return np.stack([1.0 - vaso, vaso], axis=1)

    def _hospital(
        self, mdp: SepsisMDP, seed: int, index: int, name: str, env_names: tuple[str, ...]
    ) -> tuple[Transitions, np.ndarray]:
        from icil.data.tabular.history import history_observations

        trajectory_seq, spurious_seq = np.random.SeedSequence([int(seed), index]).spawn(2)
        states, actions, lengths = sample_stays(mdp, self.n_patients, np.random.default_rng(trajectory_seq))
        target = vasopressor_given(actions)
        spurious = self._spurious(target, np.random.default_rng(spurious_seq), self.p[name])
        obs, next_obs, terminated, timesteps = history_observations(
            mdp.covariates[states], spurious, lengths, self.history
        )
        transitions = Transitions(
            obs=obs,
            actions=target if self.action == "vasopressor" else actions,
            next_obs=next_obs,
            terminated=terminated,
            env_ids=np.full(len(states), env_names.index(name)),
            episode_ids=np.repeat(np.arange(self.n_patients), lengths),
            timesteps=timesteps,
            env_names=env_names,
            n_actions=self.n_actions,
            source=f"{self.name}:{name}",
        )
        return transitions, self.clinician_probabilities(states)

    def _spurious(self, target: np.ndarray, rng: np.random.Generator, p: float) -> np.ndarray:
        column = target[:, None].astype(bool)
        if self.spurious_mechanism == "shared":
            # one draw per step, the same value in every column
            agree = rng.random((len(target), 1)) < p
            shared = np.where(agree, column, ~column)
            return np.repeat(shared, self.n_spurious, axis=1).astype(np.float32)
        shape = (len(target), self.n_spurious)
        agree = rng.random(shape) < p
        if self.spurious_mechanism == "complement":
            other = ~column
        else:
            base_rate = float(target.mean()) if len(target) else 0.0
            other = rng.random(shape) < base_rate
        return np.where(agree, column, other).astype(np.float32)

    def table_options(self) -> dict[str, Any]:
        """Keyword arguments of :func:`icil.data.tabular.from_table.transitions_from_table` for this suite's tables."""
        return {
            "covariates": list(COVARIATE_NAMES),
            "current_covariates": list(self.spurious_names),
            "history": self.history,
            "test_site": self.test_env_name,
            "n_actions": self.n_actions,
        }

    def to_table(self, cohorts: ClinicalCohorts, path: str | Path | None = None):
        """The cohorts as a long table (one row per patient and step); see ``icil.data.tabular``."""
        from icil.data.tabular.to_table import transitions_to_table

        return transitions_to_table(
            [cohorts.train, cohorts.test],
            path,
            history=self.history,
            covariate_names=COVARIATE_NAMES,
            current_names=self.spurious_names,
        )

    def to_json(self) -> dict[str, Any]:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values["train_p"] = list(self.train_p)
        return values

    def manifest(self, seed: int) -> dict[str, Any]:
        """What a dataset manifest records about these cohorts."""
        return {
            "suite": self.to_json(),
            "environments": {
                name: {"name": name, "p": p, "role": "test" if name == self.test_env_name else "train"}
                for name, p in self.p.items()
            },
            "expert": {"task": self.name, "algo": "clinicians (icu-sepsis expert_policy)"},
            "n_traj": self.n_patients,
            "seed": seed,
            "versions": {"icu-sepsis": load_sepsis_mdp().version},
        }


def get_clinical_suite(**options: Any) -> ClinicalSuite:
    """The ``icu-hospitals`` suite with options (``n_patients``, ``history``, ``n_spurious``,
    ``train_p``, ``test_p``, ``action`` = vasopressor | full, ``spurious_mechanism`` = complement |
    random | shared). The old option ``otherwise`` (complement | random) is read as the mechanism."""
    options = _with_legacy_otherwise(options)
    valid = {f.name for f in fields(ClinicalSuite)}
    unknown = sorted(set(options) - valid)
    if unknown:
        raise IcilError(
            f"unknown option(s) {', '.join(unknown)} for suite {SUITE_NAME}; valid: {', '.join(sorted(valid))}"
        )
    return ClinicalSuite(**options)


def _with_legacy_otherwise(options: dict[str, Any]) -> dict[str, Any]:
    """``options`` with the old ``otherwise`` (manifests and policies stored before
    ``spurious_mechanism``) renamed; both at once must agree."""
    if "otherwise" not in options:
        return options
    options = dict(options)
    otherwise = options.pop("otherwise")
    if otherwise not in LEGACY_OTHERWISE:
        raise IcilError(
            f"suite {SUITE_NAME}: unknown otherwise '{otherwise}' (the old name of spurious_mechanism); "
            f"choose one of: {', '.join(LEGACY_OTHERWISE)}, or spurious_mechanism = "
            f"{' | '.join(SPURIOUS_MECHANISMS)}"
        )
    mechanism = options.setdefault("spurious_mechanism", otherwise)
    if mechanism != otherwise:
        raise IcilError(
            f"suite {SUITE_NAME}: otherwise '{otherwise}' and spurious_mechanism '{mechanism}' disagree; "
            "give spurious_mechanism only"
        )
    return options


def clinical_suite_from_json(values: dict[str, Any]) -> ClinicalSuite:
    """The suite described by ``ClinicalSuite.to_json`` (as stored in manifests and policies,
    including those written with the old option ``otherwise``)."""
    return get_clinical_suite(**values)
