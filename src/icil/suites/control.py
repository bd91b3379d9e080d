"""Named benchmark suites: a task, its training environments, a test-environment factory and the
reference returns used to normalise scores (paper table 3, measured again here).

Control suites (CartPole-v1, Acrobot-v1, LunarLander-v3): training environments multiply the
spurious block by m = 1 (id 0) and m = 2 (id 1); each run's test environment draws
m ~ U(-1, 1)^k from a generator seeded by the run's seed (id 2).

Beyond the paper's construction (the defaults), a suite's spurious features are options: the noise
scale on the copied causal dimensions (``noise_std``), which dimensions are copied (``copied``), k,
the identifier, the training factors (``train_factors``), and further named test laws
(``test_laws``), each an evaluation environment ``test-<name>`` of every run beside the paper's
``test``. ``columns`` keeps the causal part or the spurious part of the observation only (the
control grids' ``causal-only`` and ``spurious-only`` reference rows).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from icil.data.transitions import Transitions
from icil.envs.rollout import ActFn, Trajectory, record_episodes
from icil.envs.spurious import COLUMN_SETS, SpuriousFeatures
from icil.errors import IcilError
from icil.experts import load_expert
from icil.io import check_name

PROTOCOLS = ("paper", "official")
TEST_FACTORS = ("uniform", "eigenvectors")
"""How a run's test environment draws its spurious factors: the paper's ``m ~ U(-1, 1)^k`` or the
official code's mixing matrix (eigenvectors of ``sym(U(0, 1)^{3x3}) + 3I``, k = 3)."""


@dataclass(frozen=True)
class TaskInfo:
    gym_id: str
    raw_dim: int
    n_actions: int
    random_return: float
    expert_return: float


# R_random: uniform random actions; R_expert: the shipped expert (src/icil/experts/weights).
# Both are means over 1000 episodes of the raw task, seeds 0..999, measured by
# `python benchmarks/reference_returns.py` (its output is in benchmarks/reference_returns.json).
TASKS: dict[str, TaskInfo] = {
    "cartpole": TaskInfo("CartPole-v1", 4, 2, random_return=21.88, expert_return=500.0),
    "acrobot": TaskInfo("Acrobot-v1", 6, 3, random_return=-499.25, expert_return=-71.97),
    "lunarlander": TaskInfo("LunarLander-v3", 8, 4, random_return=-183.55, expert_return=255.81),
}


EPISODE_SEED_SPACING = 1_000_000
"""Demonstration episodes are seeded below this; evaluation episodes start at ``EVAL_SEED_OFFSET``."""

TEST_PREFIX = "test-"
"""The evaluation environment of a named test law ``name`` is ``test-<name>``."""
LAW_KINDS = ("uniform", "fixed")


@dataclass(frozen=True)
class TestLaw:
    """A named law of a run's test factors: ``uniform`` draws each factor from U(low, high) (the
    paper's law is U(-1, 1)), ``fixed`` sets every factor to ``values`` (one value, or k of them;
    -1 flips the sign of training environment 0's copies). ``id_value`` is the identifier shown
    (None: the paper's test identifier)."""

    name: str
    kind: str
    values: tuple[float, ...]
    id_value: float | None = None
    __test__ = False  # a law, not a pytest test class

    def __post_init__(self) -> None:
        check_name(self.name, "test law name")
        where = f"test law '{self.name}'"
        if self.kind not in LAW_KINDS:
            raise IcilError(f"{where}: the law is one of {', '.join(LAW_KINDS)}, got {self.kind!r}")
        values = tuple(float(v) for v in self.values)
        if not values or not all(np.isfinite(values)):
            raise IcilError(f"{where}: {self.kind} needs finite numbers, got {list(self.values)}")
        if self.kind == "uniform" and (len(values) != 2 or values[0] > values[1]):
            raise IcilError(f"{where}: uniform = [low, high] with low <= high, got {list(values)}")
        if self.id_value is not None and not np.isfinite(self.id_value):
            raise IcilError(f"{where}: id must be a finite number, got {self.id_value}")
        object.__setattr__(self, "values", values)

    @classmethod
    def parse(cls, law: TestLaw | Mapping[str, Any] | Sequence[tuple[str, Any]]) -> TestLaw:
        """A law from its table, e.g. ``{name = "outside", uniform = [2.0, 4.0], id = 2.0}``."""
        if isinstance(law, TestLaw):
            return law
        values = dict(law)
        unknown = sorted(set(values) - {"name", "id", *LAW_KINDS})
        kinds = [kind for kind in LAW_KINDS if kind in values]
        name = values.get("name")
        if not isinstance(name, str) or unknown or len(kinds) != 1:
            raise IcilError(
                f"test law {values}: a law is a table with a name and one of {' or '.join(LAW_KINDS)} "
                '(and an optional id), e.g. { name = "outside", uniform = [2.0, 4.0] }'
            )
        given = values[kinds[0]]
        numbers = given if isinstance(given, list | tuple) else (given,)
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in numbers):
            raise IcilError(f"test law '{name}': {kinds[0]} must be numbers, got {given!r}")
        return cls(name, kinds[0], tuple(numbers), values.get("id"))

    def draw(self, rng: np.random.Generator, k: int) -> np.ndarray:
        if self.kind == "uniform":
            return rng.uniform(self.values[0], self.values[1], size=k)
        if len(self.values) not in (1, k):
            raise IcilError(f"test law '{self.name}': fixed needs 1 or {k} values, got {len(self.values)}")
        return np.broadcast_to(np.array(self.values), (k,)).copy()

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            self.kind: list(self.values),
            **({"id": self.id_value} if self.id_value is not None else {}),
        }


@dataclass(frozen=True)
class ControlSuite:
    """A control task with spurious features; ``stride`` sets ``x_{t+stride}`` as next observation."""

    name: str
    n_spurious: int = 3
    include_id: bool = True
    stride: int = 1
    family: ClassVar[str] = "control"
    protocol: str = "paper"
    test_factors: str = "uniform"
    """``eigenvectors`` with the paper protocol changes only the test factors (the id stays 2);
    the official protocol always uses them."""
    noise_std: float = 0.001
    """The standard deviation of eta on the copied causal dimensions (the paper's 0.001)."""
    copied: tuple[int, ...] | None = None
    """The raw-state columns that are noised and copied (None: the paper's last three)."""
    train_factors: tuple[float, ...] = (1.0, 2.0)
    """The factor m of each training environment (train0, train1, ...; identifiers 0, 1, ...)."""
    test_laws: tuple[TestLaw, ...] = field(default=())
    """Named test laws beside the paper's ``test``; each is the environment ``test-<name>``."""
    columns: str = "all"
    """``all``, or the ``causal`` / ``spurious`` columns alone (the reference rows)."""

    def __post_init__(self) -> None:
        if self.name not in TASKS:
            raise IcilError(f"unknown suite '{self.name}'; choose one of: {', '.join(TASKS)}")
        self._check_options()
        if self.n_spurious < 1:
            raise IcilError(f"suite {self.name}: n_spurious must be at least 1, got {self.n_spurious}")
        if self.stride < 1:
            raise IcilError(f"suite {self.name}: stride must be at least 1, got {self.stride}")
        if self.protocol not in PROTOCOLS:
            raise IcilError(f"unknown protocol '{self.protocol}'; choose one of: {', '.join(PROTOCOLS)}")
        if self.protocol == "official" and (self.name != "cartpole" or self.n_spurious != 3):
            raise IcilError("the official protocol is defined for CartPole with 3 spurious variables only")
        if self.test_factors not in TEST_FACTORS:
            raise IcilError(
                f"unknown test_factors '{self.test_factors}'; choose one of: {', '.join(TEST_FACTORS)}"
            )
        if self.protocol == "official" and self.test_factors != "eigenvectors":
            object.__setattr__(self, "test_factors", "eigenvectors")
        if self.test_factors == "eigenvectors" and self.n_spurious != 3:
            raise IcilError(
                f"suite {self.name}: eigenvector test factors mix 3 spurious variables, got n_spurious={self.n_spurious}"
            )

    def _check_options(self) -> None:
        """The spurious-feature options: normalized (tuples) and checked, in one line each."""
        where = f"suite {self.name}"
        if not (isinstance(self.noise_std, int | float) and 0 <= self.noise_std < np.inf):
            raise IcilError(f"{where}: noise_std must be a non-negative number, got {self.noise_std!r}")
        if self.copied is not None:
            copied = tuple(int(c) for c in self.copied)
            raw = self.task.raw_dim
            if not copied or len(set(copied)) != len(copied) or not all(0 <= c < raw for c in copied):
                raise IcilError(
                    f"{where}: copied must list distinct columns 0 to {raw - 1}, got {list(copied)}"
                )
            object.__setattr__(self, "copied", copied)
        factors = tuple(float(f) for f in self.train_factors)
        if not factors or not all(np.isfinite(factors)):
            raise IcilError(f"{where}: train_factors must be finite numbers, got {list(self.train_factors)}")
        object.__setattr__(self, "train_factors", factors)
        laws = tuple(TestLaw.parse(law) for law in self.test_laws)
        names = [law.name for law in laws]
        if len(set(names)) != len(names):
            raise IcilError(f"{where}: test_laws names a law twice: {names}")
        object.__setattr__(self, "test_laws", laws)
        if self.columns not in COLUMN_SETS:
            raise IcilError(f"{where}: columns must be one of {', '.join(COLUMN_SETS)}, got {self.columns!r}")

    @property
    def task(self) -> TaskInfo:
        return TASKS[self.name]

    @property
    def gym_id(self) -> str:
        return self.task.gym_id

    @property
    def n_actions(self) -> int:
        return self.task.n_actions

    @property
    def obs_dim(self) -> int:
        return self.train_envs()[0].obs_dim

    @property
    def test_id(self) -> float:
        """The paper's test identifier: the next after the training environments' (2)."""
        return float(len(self.train_factors))

    @property
    def env_names(self) -> tuple[str, ...]:
        """Every evaluation environment: the training ones, ``test``, then ``test-<law>`` per law."""
        return (*self.train_env_names, *self.test_env_names)

    @property
    def train_env_names(self) -> tuple[str, ...]:
        return tuple(f"train{i}" for i in range(len(self.train_factors)))

    @property
    def test_env_names(self) -> tuple[str, ...]:
        """``test`` (the paper's law), then ``test-<law>`` for each named law."""
        return ("test", *(TEST_PREFIX + law.name for law in self.test_laws))

    def _features(self, name: str, factors: np.ndarray, id_value: float) -> SpuriousFeatures:
        return SpuriousFeatures(
            name=name,
            raw_dim=self.task.raw_dim,
            factors=factors,
            id_value=id_value,
            include_id=self.include_id,
            noise_std=self.noise_std,
            copied=self.copied,
            columns=self.columns,
        )

    @property
    def subsample(self) -> int:
        """Keep every ``subsample``-th transition (the official code keeps every 5th)."""
        return self.stride if self.protocol == "official" else 1

    def train_envs(self) -> tuple[SpuriousFeatures, ...]:
        return tuple(
            self._features(f"train{index}", np.full(self.n_spurious, multiplier), float(index))
            for index, multiplier in enumerate(self.train_factors)
        )

    def test_env(self, seed: int) -> SpuriousFeatures:
        """The test environment of the run with this seed (its own spurious factors)."""
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7E57]))
        if self.test_factors == "eigenvectors":
            # Official code: eigenvectors of sym(U(0,1)^{3x3}) + 3I, environment id 3.
            a = rng.uniform(0.0, 1.0, size=(3, 3))
            factors = np.linalg.eig((a + a.T) / 2 + 3 * np.eye(3))[1]
            id_value = 3.0 if self.protocol == "official" else 2.0
        else:
            factors = rng.uniform(-1.0, 1.0, size=self.n_spurious)
            id_value = self.test_id
        return self._features("test", factors, id_value)

    def law_env(self, law: TestLaw, seed: int) -> SpuriousFeatures:
        """Run ``seed``'s test environment under ``law`` (its own generator: no law moves another's draw)."""
        digest = int.from_bytes(law.name.encode(), "little") % (2**63)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7E57, digest]))
        id_value = self.test_id if law.id_value is None else law.id_value
        return self._features(TEST_PREFIX + law.name, law.draw(rng, self.n_spurious), id_value)

    def env(self, name: str, seed: int) -> SpuriousFeatures:
        """An evaluation environment by name: ``train0``, ``train1``, ``test`` or ``test-<law>``."""
        if name == "test":
            return self.test_env(seed)
        for law in self.test_laws:
            if name == TEST_PREFIX + law.name:
                return self.law_env(law, seed)
        for env in self.train_envs():
            if env.name == name:
                return env
        choices = f"{', '.join(self.env_names[:-1])} or {self.env_names[-1]}"
        raise IcilError(f"suite {self.name} has no environment '{name}'; choose {choices}")

    def normalize(self, returns: np.ndarray | float) -> np.ndarray | float:
        """(R - R_random) / (R_expert - R_random)."""
        return (np.asarray(returns) - self.task.random_return) / (
            self.task.expert_return - self.task.random_return
        )

    def demonstrations(self, n_traj: int, seed: int, expert: ActFn | None = None) -> Transitions:
        """``n_traj`` expert trajectories from each training environment (the shipped expert's, or
        ``expert``'s).

        The expert acts on the raw state; each training environment records its own observation of
        it (spurious features, noise, identifier). Transitions are ``(x_t, a_t, x_{t+stride})``, with
        the reward collected over those ``stride`` steps and whether the episode ended there by
        termination or by the time limit (truncation). The same seed gives the same transitions:
        episode seeds and observation noise come from ``SeedSequence([seed, env])``."""
        act = expert if expert is not None else load_expert(self.name).act
        envs = self.train_envs()
        parts = []
        for index, env in enumerate(envs):
            sequence = np.random.SeedSequence([seed, index])
            episode_seed, noise_seed = sequence.generate_state(2)
            trajectories = record_episodes(self.gym_id, act, n_traj, int(episode_seed % EPISODE_SEED_SPACING))
            rng = np.random.default_rng(noise_seed)
            parts.append(self._transitions(trajectories, env, index, rng))
        return Transitions.concatenate(parts)

    def _transitions(
        self, trajectories: list[Trajectory], env: SpuriousFeatures, env_index: int, rng: np.random.Generator
    ) -> Transitions:
        """One training environment's trajectories as transitions ``x_t -> x_{t+stride}``."""
        stride = self.stride
        columns: dict[str, list[np.ndarray]] = {
            k: []
            for k in ("obs", "actions", "next_obs", "terminated", "truncated", "rewards", "t", "episode")
        }
        for episode, trajectory in enumerate(trajectories):
            observations = env.observe(trajectory.states, rng)
            length = trajectory.length
            if self.protocol == "official":
                # Official buffer: every stride-th step of range(T - stride - 1); never a terminal.
                starts = np.arange(0, max(length - stride - 1, 0), self.subsample)
            else:
                starts = np.arange(0, max(length - stride + 1, 0))
            ends = starts + stride
            columns["obs"].append(observations[starts])
            columns["actions"].append(trajectory.actions[starts])
            columns["next_obs"].append(observations[ends])
            columns["terminated"].append((ends == length) & trajectory.terminated)
            columns["truncated"].append((ends == length) & trajectory.truncated)
            columns["rewards"].append(_stride_rewards(trajectory.rewards, starts, stride))
            columns["t"].append(starts)
            columns["episode"].append(np.full(len(starts), episode))
        n = sum(len(a) for a in columns["actions"])
        return Transitions(
            obs=np.concatenate(columns["obs"]),
            actions=np.concatenate(columns["actions"]),
            next_obs=np.concatenate(columns["next_obs"]),
            terminated=np.concatenate(columns["terminated"]),
            truncated=np.concatenate(columns["truncated"]),
            rewards=np.concatenate(columns["rewards"]),
            env_ids=np.full(n, env_index),
            episode_ids=np.concatenate(columns["episode"]),
            timesteps=np.concatenate(columns["t"]),
            env_names=self.train_env_names,
            n_actions=self.n_actions,
        )

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "n_spurious": self.n_spurious,
            "include_id": self.include_id,
            "stride": self.stride,
            "protocol": self.protocol,
            # only when set, so that stored suites (and config hashes) from before it stay the same
            **(
                {"test_factors": self.test_factors}
                if self.test_factors != "uniform" and self.protocol != "official"
                else {}
            ),
            **self._options_json(),
        }

    def _options_json(self) -> dict[str, Any]:
        """The spurious-feature options that differ from the paper's (the rest is left out)."""
        options = {
            "noise_std": (self.noise_std, 0.001),
            "copied": (list(self.copied) if self.copied is not None else None, None),
            "train_factors": (list(self.train_factors), [1.0, 2.0]),
            "test_laws": ([law.to_json() for law in self.test_laws], []),
            "columns": (self.columns, "all"),
        }
        return {name: value for name, (value, default) in options.items() if value != default}


def _stride_rewards(rewards: np.ndarray, starts: np.ndarray, stride: int) -> np.ndarray:
    """The reward summed over steps ``start .. start + stride - 1`` for each start (exact for stride 1)."""
    if len(starts) == 0:  # an episode shorter than the stride: no window, no transition
        return np.zeros(0)
    return np.lib.stride_tricks.sliding_window_view(rewards, stride).sum(axis=1)[starts]


def get_suite(
    name: str,
    n_spurious: int = 3,
    include_id: bool = True,
    stride: int | None = None,
    protocol: str = "paper",
    test_factors: str = "uniform",
    noise_std: float = 0.001,
    copied: Sequence[int] | None = None,
    train_factors: Sequence[float] = (1.0, 2.0),
    test_laws: Sequence[TestLaw | Mapping[str, Any]] = (),
    columns: str = "all",
) -> ControlSuite:
    """A suite by name; ``protocol="official"`` is the official code's CartPole set-up (stride 5).
    The other options are the spurious-feature variants (the defaults are the paper's)."""
    if stride is None:
        stride = 5 if protocol == "official" else 1
    return ControlSuite(
        name,
        n_spurious=n_spurious,
        include_id=include_id,
        stride=stride,
        protocol=protocol,
        test_factors=test_factors,
        noise_std=noise_std,
        copied=None if copied is None else tuple(copied),
        train_factors=tuple(train_factors),
        test_laws=tuple(test_laws),
        columns=columns,
    )


def suite_from_json(values: dict) -> ControlSuite:
    """The suite described by ``ControlSuite.to_json`` (as stored in manifests and policies)."""
    try:
        return ControlSuite(**values)
    except TypeError as error:
        raise IcilError(f"suite description {values} is not valid ({error})") from None
