"""Deep CORAL (Sun & Saenko, "Deep CORAL: Correlation Alignment for Deep Domain Adaptation", ECCV
2016 workshops) in DomainBed's domain-generalisation form (``facebookresearch/DomainBed``,
``algorithms.CORAL``, the ``"mean_cov"`` kernel of ``AbstractMMD``): the risk on each training
environment, plus the mismatch of the first two moments of the learned features between every pair
of environments.

With phi(x) the policy network's penultimate features (the last hidden layer's activations, which
the output layer reads), mu_e and C_e their mean and covariance over environment e's rows of the
batch (C_e with the n_e - 1 denominator, as DomainBed), and H their width,

    L = 1/E sum_e R_e  +  gamma * 1/P sum_{i<j} D_ij,
    D_ij = 1/H sum_h (mu_i - mu_j)_h^2  +  1/H^2 sum_{h,k} (C_i - C_j)_hk^2,

over the P = E (E - 1) / 2 pairs of environments present in the batch (DomainBed's
``mean_diff + cova_diff``, each a ``.pow(2).mean()``); the penalty is 0 with fewer than two. DomainBed
does not rescale the loss, and neither does this. Default: DomainBed's ``mmd_gamma`` 1.

``CORAL`` is mixed in before a ``NetworkPolicy`` method whose ``ImitationRisk`` gives its features
(``class BCCORAL(CORAL, BC)``): through ``icil.methods.irm.EnvRiskObjective`` it balances the
batches across environments and answers the one ``imitation_loss`` hook. DomainBed's featurizer is
the network up to its linear classifier; here it is the same split of the policy network
(``MLP.features``, and ``FrameCNN.features`` on frames).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from icil.errors import IcilError
from icil.methods import irm
from icil.methods.bc import BC, BCConfig
from icil.methods.method import MethodConfig, Metrics
from icil.methods.train_state import ImitationRisk


@dataclass(frozen=True)
class CORALConfig(MethodConfig):
    """CORAL hyperparameters (DomainBed's default penalty weight 1)."""

    coral_gamma: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 <= self.coral_gamma < math.inf:
            raise IcilError(
                f"config field 'coral_gamma' must be a non-negative finite number, got {self.coral_gamma}"
            )


def env_feature_moments(features: jax.Array, masks: jax.Array) -> tuple[jax.Array, jax.Array]:
    """mu_e ``(E, H)`` and C_e = 1/(n_e - 1) sum_{i in e} (phi_i - mu_e)(phi_i - mu_e)^T ``(E, H, H)``.

    An environment with one row has C_e = 0; an absent one has mu_e = 0 and C_e = 0.
    """
    counts = masks.sum(axis=1)
    means = (masks @ features) / jnp.maximum(counts, 1.0)[:, None]
    centred = masks[:, :, None] * (features[None, :, :] - means[:, None, :])
    covariances = jnp.einsum("ebh,ebk->ehk", centred, centred) / jnp.maximum(counts - 1.0, 1.0)[:, None, None]
    return means, covariances


def coral_penalty(features: jax.Array, masks: jax.Array) -> jax.Array:
    """1/P sum_{i<j} [ mean_h (mu_i - mu_j)_h^2 + mean_hk (C_i - C_j)_hk^2 ] over the P pairs of
    environments present; 0 with fewer than two."""
    means, covariances = env_feature_moments(features, masks)
    mean_diff = ((means[:, None] - means[None, :]) ** 2).mean(axis=-1)
    cova_diff = ((covariances[:, None] - covariances[None, :]) ** 2).mean(axis=(-2, -1))
    present = masks.sum(axis=1) > 0
    n_envs = masks.shape[0]
    pairs = jnp.triu(jnp.ones((n_envs, n_envs), bool), k=1) & present[:, None] & present[None, :]
    return jnp.where(pairs, mean_diff + cova_diff, 0.0).sum() / jnp.maximum(pairs.sum(), 1)


def coral_loss(risks: jax.Array, penalty: jax.Array, masks: jax.Array, gamma: float) -> jax.Array:
    """L = 1/E sum_e R_e + gamma * penalty, over the environments present (not rescaled)."""
    return irm.mean_over_envs(risks, masks) + gamma * penalty


class CORAL(irm.EnvRiskObjective):
    """The CORAL variant of the ``NetworkPolicy`` method it is mixed in before: batches balanced
    across training environments, and the mean risk plus gamma times the feature-moment mismatch."""

    config: CORALConfig

    def env_objective(
        self, risks: jax.Array, masks: jax.Array, risk: ImitationRisk, step: jax.Array, carry: Any
    ) -> tuple[jax.Array, Metrics, Any]:
        """L = 1/E sum_e R_e + gamma * ``coral_penalty`` of the policy network's penultimate features."""
        if risk.features is None:
            raise IcilError(
                f"{self.name}: CORAL needs the policy network's features, which this risk does not give"
            )
        penalty = coral_penalty(risk.features(), masks)
        return coral_loss(risks, penalty, masks, self.config.coral_gamma), {"coral_penalty": penalty}, carry


@dataclass(frozen=True)
class BCCORALConfig(BCConfig, CORALConfig):
    """BC-CORAL: BC's hyperparameters plus CORAL's penalty weight (1)."""


class BCCORAL(CORAL, BC):
    """Behaviour cloning with CORAL's feature alignment across environments, batches balanced."""

    name = "bc-coral"
    Config = BCCORALConfig
