"""The ICU-Sepsis MDP (PyPI ``icu-sepsis``) that the ``icu-hospitals`` suite (``icil.suites.clinical``)
samples its patients from, and the sampling of stays under the clinicians' policy.

MIMIC-III needs credentialed access, so the hospitals are simulated from **ICU-Sepsis** (PyPI
``icu-sepsis``, MIT; Choudhary et al. 2024), a tabular MDP estimated from the MIMIC-III sepsis cohort of
Komorowski et al. (2018). The package ships, in ``icu_sepsis/envs/assets/dynamics.npz``:

- ``tx_mat`` (716, 25, 716): transition probabilities. States 0..712 are patient states, 713 death,
  714 survival (discharge) and 715 an absorbing state unreachable from the others; inadmissible actions
  already carry the package's default "mean" dynamics, so sampling ``tx_mat`` is what ``env.step`` does.
- ``d_0`` (716,): the admission-state distribution.
- ``expert_policy`` (716, 25): the clinicians' policy, estimated from the logged actions.
- ``state_cluster_centers`` (716, 47): the 47 normalised clinical covariates of each state (its k-means
  centroid, so every patient in a state has the same covariates); zero for the three terminal states.
  The columns are unnamed in the package; ``COVARIATE_NAMES`` gives them in the order of the upstream
  build script (binary, z-scored, log-z-scored columns of the AI Clinician extract).

Actions: index ``a = 5 * fluid_level + vasopressor_level`` (levels 0..4, 0 = none), as built by the
upstream script (``n_action_levels * ac_fluid + ac_vaso``) and decoded by its ``FlattenActionWrapper``.
The default binary action is "vasopressor given" (``a % 5 > 0``, base rate about 14% of hours);
``action="full"`` keeps the 25 actions.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from icil.errors import IcilError

N_LEVELS = 5
N_FULL_ACTIONS = N_LEVELS * N_LEVELS
FIRST_TERMINAL_STATE = 713  # 713 death, 714 survival, 715 absorbing (unreachable)
MAX_STEPS = 10_000  # a safety net only: stays under the clinicians' policy last 142 steps at most in 20000

# Column order of ``state_cluster_centers``: colbin + colnorm + collog of the upstream build script
# (icu-sepsis/icu-sepsis, packages/icu_sepsis_helpers/.../create_rl_table.py).
COVARIATE_NAMES: tuple[str, ...] = (
    # binary, shifted by -0.5 (re_admission by a further +0.6 upstream)
    "gender",
    "mechvent",
    "max_dose_vaso",
    "re_admission",
    # z-scored
    "age",
    "Weight_kg",
    "GCS",
    "HR",
    "SysBP",
    "MeanBP",
    "DiaBP",
    "RR",
    "Temp_C",
    "FiO2_1",
    "Potassium",
    "Sodium",
    "Chloride",
    "Glucose",
    "Magnesium",
    "Calcium",
    "Hb",
    "WBC_count",
    "Platelets_count",
    "PTT",
    "PT",
    "Arterial_pH",
    "paO2",
    "paCO2",
    "Arterial_BE",
    "HCO3",
    "Arterial_lactate",
    "SOFA",
    "SIRS",
    "Shock_Index",
    "PaO2_FiO2",
    "cumulated_balance",
    # log then z-scored (input_total doubled upstream)
    "SpO2",
    "BUN",
    "Creatinine",
    "SGOT",
    "SGPT",
    "Total_bili",
    "INR",
    "input_total",
    "input_4hourly",
    "output_total",
    "output_4hourly",
)
N_COVARIATES = len(COVARIATE_NAMES)


@dataclass(frozen=True)
class SepsisMDP:
    """The arrays of the installed ``icu-sepsis`` package (read-only)."""

    transitions: np.ndarray  # (S, A, S)
    initial: np.ndarray  # (S,)
    policy: np.ndarray  # (S, A), clinicians
    covariates: np.ndarray  # (S, 47)
    version: str

    @property
    def n_states(self) -> int:
        return self.initial.shape[0]


@lru_cache(maxsize=1)
def load_sepsis_mdp() -> SepsisMDP:
    """Read ICU-Sepsis's ``dynamics.npz`` directly (without importing the package, which pulls in gym)."""
    spec = importlib.util.find_spec("icu_sepsis")
    if spec is None or not spec.submodule_search_locations:
        raise IcilError(
            "the icu-hospitals suite needs the 'icu-sepsis' package: pip install icu-sepsis "
            "(or bring your own data with 'icil collect --from-table')"
        )
    assets = Path(next(iter(spec.submodule_search_locations))) / "envs" / "assets"
    file = assets / "dynamics.npz"
    if not file.is_file():
        raise IcilError(f"{file}: file not found (is the icu-sepsis installation complete?)")
    with np.load(file, allow_pickle=False) as archive:
        arrays = {
            name: np.array(archive[key], dtype=np.float64)
            for name, key in (
                ("transitions", "tx_mat"),
                ("initial", "d_0"),
                ("policy", "expert_policy"),
                ("covariates", "state_cluster_centers"),
            )
        }
    n_states = arrays["initial"].shape[0]
    expected = {
        "transitions": (n_states, N_FULL_ACTIONS, n_states),
        "policy": (n_states, N_FULL_ACTIONS),
        "covariates": (n_states, N_COVARIATES),
    }
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise IcilError(f"{file}: '{name}' has shape {arrays[name].shape}, expected {shape}")
    meta = assets / "metadata.json"
    if meta.is_file() and json.loads(meta.read_text()).get("n_actions", N_FULL_ACTIONS) != N_FULL_ACTIONS:
        raise IcilError(f"{meta}: expected {N_FULL_ACTIONS} actions (5 fluid x 5 vasopressor levels)")
    for value in arrays.values():
        value.setflags(write=False)
    try:
        version = importlib.metadata.version("icu-sepsis")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    return SepsisMDP(**arrays, version=version)


def vasopressor_given(actions: np.ndarray) -> np.ndarray:
    """1 where the 25-action index gives a vasopressor (``a % 5 > 0``), else 0."""
    return (np.asarray(actions) % N_LEVELS > 0).astype(np.int32)


def sample_stays(
    mdp: SepsisMDP, n_patients: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stays under the clinicians' policy, sampled from the MDP arrays (vectorised over patients).

    Returns the visited non-terminal states and the 25-action indices, ordered by patient then step
    (both ``(sum(lengths),)``), and each stay's length ``(n_patients,)``.
    """
    policy_cdf = _normalised_cdf(mdp.policy[:FIRST_TERMINAL_STATE])
    state = _draw(_normalised_cdf(mdp.initial[None]), rng.random(n_patients), rows=np.zeros(n_patients, int))
    patients, steps, visited, taken = [], [], [], []
    alive = np.arange(n_patients)
    for step in range(MAX_STEPS):
        if not len(alive):
            break
        action = _draw(policy_cdf, rng.random(len(alive)), rows=state)
        patients.append(alive)
        steps.append(np.full(len(alive), step))
        visited.append(state)
        taken.append(action)
        next_cdf = _normalised_cdf(mdp.transitions[state, action])
        state = _draw(next_cdf, rng.random(len(alive)))
        keep = state < FIRST_TERMINAL_STATE
        alive, state = alive[keep], state[keep]
    else:
        raise IcilError(f"icu-sepsis: {len(alive)} stays still running after {MAX_STEPS} steps")
    patient, step = np.concatenate(patients), np.concatenate(steps)
    order = np.lexsort((step, patient))
    lengths = np.bincount(patient, minlength=n_patients)
    return np.concatenate(visited)[order], np.concatenate(taken)[order], lengths


def _normalised_cdf(probabilities: np.ndarray) -> np.ndarray:
    cdf = np.cumsum(probabilities, axis=-1)
    return cdf / cdf[..., -1:]


def _draw(cdf: np.ndarray, uniforms: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """Index of the first entry of each CDF row above the uniform (a categorical draw)."""
    table = cdf if rows is None else cdf[rows]
    return (table <= uniforms[:, None]).sum(axis=1)
