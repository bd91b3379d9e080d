"""RCAL: reward-regularised classification for apprenticeship learning (Piot et al. 2014).

The network's outputs Q_theta(x, .) are both the action logits and the score function whose
implied reward R_Q(x, a) = Q(x, a) - gamma * max_b Q(x', b) is kept sparse (ICIL appendix E,
reference section 3; no official code exists, this is the neural version used by EDM and ICIL):

    L_RCAL(theta) = 1/B sum_i CE(Q(x_i, .), a_i) + lambda * 1/B sum_i | Q(x_i, a_i) - gamma max_b Q(x'_i, b) |

with lambda = 0.01 and gamma = 0.99. At a terminal transition R_Q(x, a) = Q(x, a). The gradient is
the full gradient through both Q(x, a) and max_b Q(x', b) (``rcal_semi_gradient`` detaches the
next-state term, a TD-style ablation); |.| has subgradient sign(.), 0 at 0. ``next_obs`` is
x_{t+stride} as collected, so R_Q is a stride-step quantity when the data's stride is above 1.

RCAL-IRM (``RCALIRM``, reference section 6.4) puts the dummy scale w on Q everywhere:

    R_e(w) = CE_e(w Q(x), a) + lambda * mean_e | w Q(x, a) - gamma max_b w Q(x', b) |

and penalises P_e = (d R_e / dw |_{w=1})^2 (``irm_penalty="risk"``), or, by default
(``irm_penalty="ce"``, the ICIL appendix's R^e_BC = CE), P_e = (d CE_e(w Q, a) / dw)^2 with the
reward term added unscaled outside the penalty. Both add the same environment-mean risk.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from icil.errors import IcilError
from icil.methods import irm
from icil.methods.method import Batch, MethodConfig, Metrics, Params
from icil.methods.train_state import ImitationRisk, ScaledRisk, SingleLossPolicy


@dataclass(frozen=True)
class RCALConfig(MethodConfig):
    """RCAL hyperparameters: shared defaults (appendix E) plus the reward regulariser."""

    rcal_lambda: float = 0.01
    gamma: float = 0.99
    rcal_semi_gradient: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.rcal_lambda >= 0:
            raise IcilError(f"config field 'rcal_lambda' must be non-negative, got {self.rcal_lambda}")
        if not 0 <= self.gamma <= 1:
            raise IcilError(f"config field 'gamma' must be in [0, 1], got {self.gamma}")


def implied_reward(
    q: jax.Array,
    q_next: jax.Array,
    actions: jax.Array,
    terminated: jax.Array,
    gamma: float,
    semi_gradient: bool = False,
) -> jax.Array:
    """R_Q(x_i, a_i) = Q(x_i, a_i) - gamma * (1 - done_i) * max_b Q(x'_i, b), shape ``(B,)``.

    With ``semi_gradient`` the next-state term is a stop-gradient target.
    """
    taken = jnp.take_along_axis(q, actions[:, None], axis=-1)[:, 0]
    best_next = q_next.max(axis=-1)
    if semi_gradient:
        best_next = jax.lax.stop_gradient(best_next)
    return taken - gamma * jnp.where(terminated, 0.0, best_next)


def reward_sparsity(reward: jax.Array) -> jax.Array:
    """Per-row |R_Q(x_i, a_i)|, the L1 sparsity term before the 1/B mean and lambda."""
    return jnp.abs(reward)


def rcal_loss(
    q: jax.Array,
    q_next: jax.Array,
    actions: jax.Array,
    terminated: jax.Array,
    config: RCALConfig,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L_RCAL = 1/B sum_i CE(Q(x_i), a_i) + lambda 1/B sum_i |R_Q(x_i, a_i)|."""
    ce = irm.per_sample_cross_entropy(q, actions).mean()
    reward = implied_reward(q, q_next, actions, terminated, config.gamma, config.rcal_semi_gradient)
    sparsity = reward_sparsity(reward).mean()
    return ce + config.rcal_lambda * sparsity, {"ce": ce, "reward_l1": sparsity}


def rcal_env_risks(
    q: jax.Array,
    q_next: jax.Array,
    actions: jax.Array,
    terminated: jax.Array,
    masks: jax.Array,
    config: RCALConfig,
    w: jax.Array,
) -> ScaledRisk:
    """R_g(w) = CE_g(w Q, a) + lambda * mean_g |R_{wQ}|, and CE_g(w Q, a), per row group ``(G,)``.

    ``masks`` ``(G, B)`` are the row groups (environments, or their halves).
    """
    ce = irm.env_cross_entropy(w * q, actions, masks)
    reward = implied_reward(w * q, w * q_next, actions, terminated, config.gamma, config.rcal_semi_gradient)
    sparsity = config.rcal_lambda * irm.env_means(reward_sparsity(reward), masks)
    return ScaledRisk(ce + sparsity, ce)


class RCAL(SingleLossPolicy):
    name = "rcal"
    Config = RCALConfig
    runs_on_frames = True  # Q is the policy network: appendix E's CNN on frames

    def q_values(self, params: Params, batch: Batch) -> tuple[jax.Array, jax.Array]:
        """Q(x, .) and Q(x', .) from one forward pass of the same network."""
        both = self.policy_network.apply(params, jnp.concatenate([batch.obs, batch.next_obs]))
        return both[: len(batch.obs)], both[len(batch.obs) :]

    def loss(
        self, params: Params, batch: Batch, step: jax.Array, carry: Any = None
    ) -> tuple[jax.Array, tuple[Metrics, Any]]:
        """L_RCAL, or (RCAL-IRM) its IRM-v1 objective over ``rcal_env_risks``."""
        q, q_next = self.q_values(params, batch)
        actions, terminated = batch.actions, batch.terminated
        risk = ImitationRisk(
            lambda: (*rcal_loss(q, q_next, actions, terminated, self.config), None),
            lambda masks, w: (rcal_env_risks(q, q_next, actions, terminated, masks, self.config, w), None),
        )
        imitation = self.imitation_loss(risk, batch.env_ids, step, carry)
        metrics = {**imitation.metrics, "accuracy": (q.argmax(-1) == actions).mean()}
        return imitation.loss, (metrics, imitation.carry)


@dataclass(frozen=True)
class RCALIRMConfig(RCALConfig, irm.IRMConfig):
    """RCAL-IRM: RCAL's hyperparameters plus IRM-v1's; ``irm_penalty`` "ce" (default) or "risk"."""


class RCALIRM(irm.IRM, RCAL):
    """RCAL on the IRM-v1 objective, batches balanced across training environments."""

    name = "rcal-irm"
    Config = RCALIRMConfig
