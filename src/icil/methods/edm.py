"""EDM: energy-based distribution matching (Jarrett, Bica, van der Schaar 2020), official ``alg/edm``.

One MLP f_theta(x) in R^{|A|} is both the policy pi(a|x) = softmax(f(x))_a and a joint energy
model whose state marginal is rho(x) ∝ exp(LSE_a f(x)_a) (reference section 4). Per batch:

    L_pi  = 1/B sum_p CE(f(x_p), a_p)
    L_rho = 1/B sum_q LSE f(x_q) - 1/B sum_p LSE f(x_p)        (contrastive divergence)
    L     = L_pi + L_rho + L_rho^2                              (the squared term is in the code)

The negatives x_q come from persistent SGLD, ascending log-density:

    x <- x + alpha * grad_x LSE f(x) + sigma * eps,   20 steps, alpha = 0.01, sigma = 0.01,

started from a replay buffer of 10,000 points of the observation's full dimension (the augmented
one, e.g. 8 for spurious CartPole, not the raw task's 4), initialised U(-1, 1), each start reset to
fresh U(-1, 1) noise with probability 0.05; the final chains are written back and detached. Only
x_q is detached: f(x_q) keeps its parameter gradient. One Adam (1e-3) step per batch.

EDM-IRM (``EDMIRM``, reference section 6.5): per-environment risks
R_e(w) = CE_e(w f, a) + L_rho,e(w) + L_rho,e(w)^2 with
L_rho,e(w) = mean LSE(w f(x_q)) - mean_e LSE(w f(x_p)), the SGLD negatives shared across
environments (one chain batch per step, produced at w = 1). The default penalty is the CE's,
P_e = (d CE_e / dw)^2 (``irm_penalty="ce"``), added to 1/E sum_e (CE_e + L_rho,e + L_rho,e^2);
``irm_penalty="risk"`` penalises the derivative of the full R_e.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from icil.errors import IcilError
from icil.methods import irm
from icil.methods.energy import draw_chain_starts, init_replay_buffer, langevin_chain
from icil.methods.method import Batch, DataSpec, MethodConfig, Metrics, Params
from icil.methods.train_state import ImitationRisk, NetworkPolicy, ScaledRisk, TrainState, optimizer_step


@dataclass(frozen=True)
class EDMConfig(MethodConfig):
    """EDM hyperparameters: shared defaults plus the joint EBM's SGLD (ICIL appendix E)."""

    sgld_buffer_size: int = 10_000
    sgld_steps: int = 20
    sgld_step_size: float = 0.01
    sgld_noise: float = 0.01
    sgld_reinit: float = 0.05
    energy_weight: float = 1.0  # lambda on L_rho + L_rho^2 (1 in the reference code)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 <= self.energy_weight < float("inf"):
            raise IcilError(f"config field 'energy_weight' must be non-negative, got {self.energy_weight}")
        if self.sgld_buffer_size < 1:
            raise IcilError(
                f"config field 'sgld_buffer_size' must be at least 1, got {self.sgld_buffer_size}"
            )
        if self.sgld_steps < 0:
            raise IcilError(f"config field 'sgld_steps' must be non-negative, got {self.sgld_steps}")
        if not 0 <= self.sgld_reinit <= 1:
            raise IcilError(f"config field 'sgld_reinit' must be in [0, 1], got {self.sgld_reinit}")
        if self.sgld_step_size < 0 or self.sgld_noise < 0:
            raise IcilError("config fields 'sgld_step_size' and 'sgld_noise' must be non-negative")


class EDMState(NamedTuple):
    policy: TrainState
    buffer: jax.Array  # (sgld_buffer_size, obs_dim) persistent SGLD chains


def log_density(logits: jax.Array) -> jax.Array:
    """Unnormalised log rho(x) = LSE_a f(x)_a, shape ``(n,)``."""
    return jax.nn.logsumexp(logits, axis=-1)


def sgld_negatives(
    logits_fn: Callable[[jax.Array], jax.Array],
    buffer: jax.Array,
    key: jax.Array,
    batch_size: int,
    config: EDMConfig,
    start_range: tuple[float, float] = (-1.0, 1.0),
    unroll: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """Persistent SGLD: x <- x + alpha grad_x LSE f(x) + sigma eps from buffer starts.

    Returns the detached samples x_q ``(batch_size, d)`` and the buffer with them written back.
    ``langevin_chain`` descends an energy, so it is given E(x) = -LSE f(x). Fresh starts are
    U(``start_range``); ``unroll`` unrolls the chain (for a CNN).
    """
    start_key, chain_key = jax.random.split(key)
    starts, index = draw_chain_starts(buffer, start_key, batch_size, config.sgld_reinit, *start_range)
    samples = langevin_chain(
        lambda x: -log_density(logits_fn(x)),
        starts,
        chain_key,
        config.sgld_steps,
        config.sgld_step_size,
        config.sgld_noise,
        unroll=unroll,
    )
    return samples, buffer.at[index].set(samples)


def contrastive_divergence(logits_data: jax.Array, logits_samples: jax.Array) -> jax.Array:
    """L_rho = 1/B sum_q LSE f(x_q) - 1/B sum_p LSE f(x_p)."""
    return log_density(logits_samples).mean() - log_density(logits_data).mean()


def edm_loss(
    logits_data: jax.Array, logits_samples: jax.Array, actions: jax.Array, energy_weight: float = 1.0
) -> tuple[jax.Array, dict]:
    """L = L_pi + lambda (L_rho + L_rho^2), lambda = 1 in the reference code."""
    ce = irm.per_sample_cross_entropy(logits_data, actions).mean()
    rho = contrastive_divergence(logits_data, logits_samples)
    return ce + energy_weight * rho + energy_weight * rho**2, {"ce": ce, "l_rho": rho}


def edm_env_risks(
    logits_data: jax.Array,
    logits_samples: jax.Array,
    actions: jax.Array,
    masks: jax.Array,
    w: jax.Array,
    energy_weight: float = 1.0,
) -> ScaledRisk:
    """R_g(w) = CE_g(w f, a) + lambda (L_rho,g(w) + L_rho,g(w)^2), and CE_g(w f, a), per row group ``(G,)``.

    L_rho,g(w) = mean_q LSE(w f(x_q)) - mean_{p in g} LSE(w f(x_p)); the negatives are shared.
    ``masks`` ``(G, B)`` are the row groups (environments, or their halves).
    """
    ce = irm.env_cross_entropy(w * logits_data, actions, masks)
    rho = log_density(w * logits_samples).mean() - irm.env_means(log_density(w * logits_data), masks)
    return ScaledRisk(ce + (energy_weight * rho + energy_weight * rho**2), ce)


class EDM(NetworkPolicy):
    """On frames the chains live in the CNN's input space, pixels scaled to [0, 1], and fresh
    chains start from U(0, 1) there (the data's range, as U(-1, 1) is for the reference's inputs)."""

    name = "edm"
    Config = EDMConfig
    runs_on_frames = True
    frame_block = 1  # an update unrolls its 20 SGLD steps already

    def __init__(self, config: EDMConfig, spec: DataSpec) -> None:
        super().__init__(config, spec)
        spec.observations.check_chain_buffer(self.name, config.sgld_buffer_size)

    @property
    def start_range(self) -> tuple[float, float]:
        return self.spec.observations.sample_range

    def network_input(self, obs: jax.Array) -> jax.Array:
        """Observations in the space the chains move in: frames as float pixels in [0, 1]."""
        return self.spec.observations.as_float(obs)

    def init(self, key: jax.Array) -> EDMState:
        params_key, buffer_key = jax.random.split(key)
        buffer = init_replay_buffer(
            buffer_key, self.config.sgld_buffer_size, self.spec.input_shape, *self.start_range
        )
        return EDMState(self.init_policy(params_key), buffer)

    def loss(
        self, params: Params, batch: Batch, samples: jax.Array, step: jax.Array
    ) -> tuple[jax.Array, Metrics]:
        """L_pi + L_rho + L_rho^2 on the data and the SGLD negatives, or (EDM-IRM) its IRM-v1 objective."""
        both = self.policy_network.apply(params, jnp.concatenate([self.network_input(batch.obs), samples]))
        logits, logits_samples = both[: len(batch.obs)], both[len(batch.obs) :]
        weight = self.config.energy_weight
        risk = ImitationRisk(
            lambda: (*edm_loss(logits, logits_samples, batch.actions, weight), None),
            lambda masks, w: (edm_env_risks(logits, logits_samples, batch.actions, masks, w, weight), None),
        )
        imitation = self.imitation_loss(risk, batch.env_ids, step)
        return imitation.loss, {**imitation.metrics, "accuracy": (logits.argmax(-1) == batch.actions).mean()}

    def update(
        self, state: EDMState, batch: Batch, key: jax.Array, step: jax.Array
    ) -> tuple[EDMState, Metrics]:
        samples, buffer = sgld_negatives(
            lambda x: self.policy_network.apply(state.policy.params, x),
            state.buffer,
            key,
            len(batch.obs),
            self.config,
            self.start_range,
            unroll=self.spec.observations.unroll_chains,
        )
        policy, loss, metrics, _ = optimizer_step(
            self.optimizer, state.policy, self.loss, batch, samples, step
        )
        return EDMState(policy, buffer), {"loss": loss, **metrics}

    def policy_params(self, state: EDMState) -> Params:
        return state.policy.params


@dataclass(frozen=True)
class EDMIRMConfig(EDMConfig, irm.IRMConfig):
    """EDM-IRM: EDM's hyperparameters plus IRM-v1's; ``irm_penalty`` "ce" (default) or "risk"."""


class EDMIRM(irm.IRM, EDM):
    """EDM on the IRM-v1 objective, batches balanced across training environments."""

    name = "edm-irm"
    Config = EDMIRMConfig
