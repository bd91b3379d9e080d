"""Named benchmark suites: a task, its training environments, a test-environment factory and the
reference returns used to normalise scores (paper table 3, measured again here).

Control suites (CartPole-v1, Acrobot-v1, LunarLander-v3): training environments multiply the
spurious block by m = 1 (id 0) and m = 2 (id 1); each run's test environment draws
m ~ U(-1, 1)^k from a generator seeded by the run's seed (id 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from icil.envs.spurious import SpuriousFeatures
from icil.errors import IcilError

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


@dataclass(frozen=True)
class ControlSuite:
    """A control task with spurious features; ``stride`` sets ``x_{t+stride}`` as next observation."""

    name: str
    n_spurious: int = 3
    include_id: bool = True
    stride: int = 1
    protocol: str = "paper"
    test_factors: str = "uniform"
    """``eigenvectors`` with the paper protocol changes only the test factors (the id stays 2);
    the official protocol always uses them."""

    def __post_init__(self) -> None:
        if self.name not in TASKS:
            raise IcilError(f"unknown suite '{self.name}'; choose one of: {', '.join(TASKS)}")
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
        return self.task.raw_dim + self.n_spurious + int(self.include_id)

    @property
    def subsample(self) -> int:
        """Keep every ``subsample``-th transition (the official code keeps every 5th)."""
        return self.stride if self.protocol == "official" else 1

    def train_envs(self) -> tuple[SpuriousFeatures, ...]:
        return tuple(
            SpuriousFeatures(
                name=f"train{index}",
                raw_dim=self.task.raw_dim,
                factors=np.full(self.n_spurious, multiplier),
                id_value=float(index),
                include_id=self.include_id,
            )
            for index, multiplier in enumerate((1.0, 2.0))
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
            id_value = 2.0
        return SpuriousFeatures(
            name="test",
            raw_dim=self.task.raw_dim,
            factors=factors,
            id_value=id_value,
            include_id=self.include_id,
        )

    def env(self, name: str, seed: int) -> SpuriousFeatures:
        """An evaluation environment by name: ``train0``, ``train1`` or ``test``."""
        if name == "test":
            return self.test_env(seed)
        for env in self.train_envs():
            if env.name == name:
                return env
        raise IcilError(f"suite {self.name} has no environment '{name}'; choose train0, train1 or test")

    def normalize(self, returns: np.ndarray | float) -> np.ndarray | float:
        """(R - R_random) / (R_expert - R_random)."""
        return (np.asarray(returns) - self.task.random_return) / (
            self.task.expert_return - self.task.random_return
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
        }


def get_suite(
    name: str,
    n_spurious: int = 3,
    include_id: bool = True,
    stride: int | None = None,
    protocol: str = "paper",
    test_factors: str = "uniform",
) -> ControlSuite:
    """A suite by name; ``protocol="official"`` is the official code's CartPole set-up (stride 5)."""
    if stride is None:
        stride = 5 if protocol == "official" else 1
    return ControlSuite(
        name,
        n_spurious=n_spurious,
        include_id=include_id,
        stride=stride,
        protocol=protocol,
        test_factors=test_factors,
    )


def suite_from_json(values: dict) -> ControlSuite:
    """The suite described by ``ControlSuite.to_json`` (as stored in manifests and policies)."""
    try:
        return ControlSuite(**values)
    except TypeError as error:
        raise IcilError(f"suite description {values} is not valid ({error})") from None
