"""ValueDICE (Kostrikov, Nachum, Tompson 2020), the official TF2 ``value_dice`` update adapted to
discrete actions and strictly-batch data (ICIL appendix E; reference section 5).

Networks: an actor g_phi(x) in R^{|A|} (logits) and nu(x, onehot(a)) in R, both 2x64 ReLU MLPs
(ICIL appendix E for the control and clinical tasks; the official ValueDICE code uses 2x256:
``hidden_sizes=(256, 256)``)
with orthogonal kernels (gain 1) and zero biases; nu's output layer has no bias. Actions of the
actor are straight-through hard Gumbel-softmax draws (tau = 1): one-hot forward, softmax
gradient backward. Expert actions enter nu one-hot. With no policy replay buffer the replay
regularisation is alpha_rr = 0, and a second, independent expert batch (x~, a~, x~') takes the
replay batch's place, where it only enters the gradient penalty's interpolation. The initial
states are the expert batch states (s_0 := x, as in the official code). Per update:

    a' ~ GS(g(x')),  a_0 ~ GS(g(x)),  a~' ~ GS(g(x~'))
    d_i = nu(x_i, a_i) - gamma * (1 - done_i) * nu(x'_i, a'_i)
    J   = log 1/B sum_i exp(d_i)  -  (1 - gamma) 1/B sum_i nu(x_i, a_0,i)          (true log-mean-exp)
    GP  = mean over 2B points z of (|| grad_z nu(z) + eps || - 1)^2,
          z = u [x, a] + (1 - u) [x~, a~]  and  u [x', a'] + (1 - u) [x~', a~'],  u ~ U(0, 1)
    nu minimises  J + 10 GP,     the actor minimises  -J + OrthReg(actor),

both gradients from one forward pass, applied simultaneously (the actor sees the pre-update nu).
OrthReg = 1e-4 sum_layers sum_{i != j} [(K^T K)_ij]^2 over all the actor's Dense kernels K
(shape [in, out], as in Keras). Adam: nu 1e-3 (``learning_rate``), actor 1e-5
(``actor_learning_rate``), eps 1e-7 (Keras). Batch 64 (each of the two expert batches), 10k
updates: with actor lr 1e-5 the actor barely leaves its init in 10k updates (the official online
runs use about 5e5); ``steps`` and ``hidden_sizes`` are configurable and recorded with the config.
Terminal transitions drop nu(x', a') (the absorbing state's value is taken as 0). Test action:
argmax g(x), the actor's mode.

``normalize_states=True`` normalises states by the expert mean and std + 1e-3 before both networks,
as the official ``train_eval.py`` does; the default feeds raw states, as ICIL's baseline does (the
reference's decision, for comparability; the identifier column then does not map the test id far
outside the training range), and model selection searches both. This matters: the GP pins nu's input gradient to norm 1, so on raw CartPole states (pole angle std
0.006) nu cannot tell the expert's action from the actor's near the decision boundary, and actor
and nu plateau at about 0.8 training accuracy (CartPole N = 20). The engine gives a method no
data at init, so the moments are the running moments of the expert batches seen so far (exact
merge of batch moments), which reach the dataset's within a few hundred updates; the policy
keeps them with the actor's parameters. A test environment is normalised with the training
moments, so an environment-id feature (0/1 in training) maps a test id 3 to about 5.

ValueDICE-IRM (``ValueDICEIRM``, reference section 6.6): the dummy scale w multiplies the actor's
logits inside the Gumbel-softmax, a(w) = GS(w g(x)), with the same Gumbel noise for J_e and its
w-derivative. Per environment

    J_e(w) = log mean_e exp(nu(x, a) - gamma nu(x', a'(w))) - (1 - gamma) mean_e nu(x, a_0(w)),

the actor minimises [ -1/E sum_e J_e + lambda_t 1/E sum_e (dJ_e/dw |_{w=1})^2 + OrthReg ] / max(lambda_t, 1)
and nu minimises 1/E sum_e J_e + 10 GP, unpenalised. ``irm_penalty="risk"`` (this default) is that
penalty; ``"ce"`` instead penalises d/dw CE_e(w g(x), a) against the expert actions, which injects
a supervised BC signal that ValueDICE itself does not use. ``irm_estimator="split"`` multiplies the
derivatives of the two halves of each environment's rows (see ``icil.methods.irm``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from icil.errors import IcilError
from icil.methods import irm
from icil.methods.gumbel import straight_through_gumbel_softmax
from icil.methods.method import Batch, MethodConfig, Metrics, Params, Phase
from icil.methods.train_state import ImitationRisk, NetworkPolicy, ScaledRisk, TrainState, optimizer_steps

EPS = float(np.finfo(np.float32).eps)


@dataclass(frozen=True)
class ValueDICEConfig(MethodConfig):
    """ValueDICE hyperparameters. ``learning_rate`` is nu's; ``hidden_sizes`` is both networks'."""

    hidden_sizes: tuple[int, ...] = (64, 64)
    actor_learning_rate: float = 1e-5
    gamma: float = 0.99
    gradient_penalty: float = 10.0
    orthogonal_reg: float = 1e-4
    gumbel_temperature: float = 1.0
    adam_eps: float = 1e-7
    normalize_states: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.actor_learning_rate > 0:
            raise IcilError(
                f"config field 'actor_learning_rate' must be positive, got {self.actor_learning_rate}"
            )
        if not 0 <= self.gamma < 1:
            raise IcilError(f"config field 'gamma' must be in [0, 1), got {self.gamma}")
        if not self.gumbel_temperature > 0:
            raise IcilError(
                f"config field 'gumbel_temperature' must be positive, got {self.gumbel_temperature}"
            )
        for name in ("gradient_penalty", "orthogonal_reg"):
            if not getattr(self, name) >= 0:
                raise IcilError(f"config field '{name}' must be non-negative, got {getattr(self, name)}")
        if not self.adam_eps > 0:
            raise IcilError(f"config field 'adam_eps' must be positive, got {self.adam_eps}")


class OrthogonalMLP(nn.Module):
    """Dense-ReLU layers and a linear output, all kernels orthogonal (Keras 'orthogonal'), biases 0."""

    hidden_sizes: Sequence[int]
    out_size: int
    use_output_bias: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        init = nn.initializers.orthogonal(1.0)
        for size in self.hidden_sizes:
            x = nn.relu(nn.Dense(size, kernel_init=init)(x))
        return nn.Dense(self.out_size, use_bias=self.use_output_bias, kernel_init=init)(x)


NORMALIZATION_EPS = 1e-3  # official train_eval.py: (s - mean) / (std + 1e-3)


class ObsMoments(NamedTuple):
    """Mean and variance of the expert observations seen so far, and their count."""

    count: jax.Array
    mean: jax.Array
    var: jax.Array

    @classmethod
    def empty(cls, obs_dim: int) -> ObsMoments:
        return cls(jnp.zeros(()), jnp.zeros(obs_dim), jnp.ones(obs_dim))

    def merge(self, obs: jax.Array) -> ObsMoments:
        """The moments of the rows seen so far and ``obs`` (Chan et al.'s pairwise merge)."""
        count = self.count + obs.shape[0]
        share = obs.shape[0] / count
        delta = obs.mean(0) - self.mean
        var = self.var + share * (obs.var(0) - self.var) + share * (1.0 - share) * delta**2
        return ObsMoments(count, self.mean + share * delta, var)

    def scale(self) -> jax.Array:
        return jnp.sqrt(self.var) + NORMALIZATION_EPS


def normalize(obs: jax.Array, mean: jax.Array, scale: jax.Array) -> jax.Array:
    return (obs - mean) / scale


class ValueDICEState(NamedTuple):
    actor: TrainState
    nu: TrainState
    obs_moments: ObsMoments | None = None  # None unless ``normalize_states``


# --------------------------------------------------------------------------- loss terms


def bellman_residual(nu: jax.Array, nu_next: jax.Array, terminated: jax.Array, gamma: float) -> jax.Array:
    """d_i = nu(x_i, a_i) - gamma * (1 - done_i) * nu(x'_i, a'_i), shape ``(B,)``."""
    return nu - gamma * jnp.where(terminated, 0.0, nu_next)


def log_mean_exp(d: jax.Array) -> jax.Array:
    """The non-linear term, exactly: L_nl = log 1/B sum_i exp(d_i) = LSE(d) - log B."""
    return jax.nn.logsumexp(d) - jnp.log(d.shape[0])


def official_nonlinear_surrogate(d: jax.Array, weights: jax.Array | None = None) -> jax.Array:
    """The official code's stand-in for L_nl: sum_i sg[softmax_w(d)_i] d_i (uniform w by default).

    Same first-order gradient as ``log_mean_exp`` (for uniform weights), different value and a
    different mixed second derivative (it ignores how the softmax weights depend on the
    parameters), so it must not be used under an IRM penalty. Kept for tests and comparison.
    """
    weights = jnp.full(d.shape, 1.0 / d.shape[0]) if weights is None else weights / weights.sum()
    shifted = d - d.max()
    softmax = weights * jnp.exp(shifted) / (weights * jnp.exp(shifted)).sum()
    return (jax.lax.stop_gradient(softmax) * d).sum()


def linear_term(nu_initial: jax.Array, gamma: float) -> jax.Array:
    """L_lin = (1 - gamma) 1/B sum_i nu(s_0,i, a_0,i), with s_0 := x (alpha_rr = 0)."""
    return (1.0 - gamma) * nu_initial.mean()


def dice_objective(d: jax.Array, nu_initial: jax.Array, gamma: float) -> jax.Array:
    """J = log 1/B sum_i exp(d_i) - (1 - gamma) 1/B sum_i nu(x_i, a_0,i); nu min, actor max."""
    return log_mean_exp(d) - linear_term(nu_initial, gamma)


def gradient_penalty(nu_fn: Callable[[Any], jax.Array], points: Any) -> jax.Array:
    """GP = mean_z (|| grad_z nu(z) + eps || - 1)^2 over the interpolated points.

    ``points`` are ``(n, d)`` vectors [x, a], or on frames the pair (pixel stacks, actions), whose
    row gradient is the concatenation of both parts'. ``nu_fn`` maps points to ``(n,)``; the rows
    are independent, so the gradient of the sum is the per-row gradient. It is differentiated
    again w.r.t. nu's parameters by the caller.
    """
    grads = jax.tree.map(lambda g: g + EPS, jax.grad(lambda z: nu_fn(z).sum())(points))
    if isinstance(grads, jax.Array):  # vectors: the norm the committed tables were trained with
        norms = jnp.linalg.norm(grads, axis=-1)
    else:
        norms = jnp.sqrt(
            sum(jnp.sum(g.reshape(g.shape[0], -1) ** 2, axis=-1) for g in jax.tree.leaves(grads))
        )
    return ((norms - 1.0) ** 2).mean()


@jax.custom_vjp
def _off_diagonal_gram_energy(kernel: jax.Array) -> jax.Array:
    """sum_{i != j} [(K^T K)_ij]^2 for one kernel K [in, out]."""
    gram = kernel.T @ kernel
    return jnp.sum((gram * (1.0 - jnp.eye(gram.shape[0], dtype=gram.dtype))) ** 2)


def _off_diagonal_gram_energy_fwd(kernel: jax.Array) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    gram = kernel.T @ kernel
    off = gram * (1.0 - jnp.eye(gram.shape[0], dtype=gram.dtype))
    return jnp.sum(off**2), (kernel, off)


def _off_diagonal_gram_energy_bwd(
    residuals: tuple[jax.Array, jax.Array], cotangent: jax.Array
) -> tuple[jax.Array]:
    # d/dK sum (off(K^T K))^2 = 4 K off(K^T K): one matmul instead of autodiff's two
    kernel, off = residuals
    return (4.0 * cotangent * (kernel @ off),)


_off_diagonal_gram_energy.defvjp(_off_diagonal_gram_energy_fwd, _off_diagonal_gram_energy_bwd)


def orthogonal_regularization(params: Params, coefficient: float) -> jax.Array:
    """OrthReg = c * sum over Dense kernels K [in, out] of sum_{i != j} [(K^T K)_ij]^2 (Keras version).

    Dense layers only, as the official code regularises its Dense layers: on frames the CNN's
    convolution kernels (4-D) are left out.
    """
    total = jnp.zeros(())
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        if getattr(path[-1], "key", None) == "kernel" and leaf.ndim == 2:
            total = total + _off_diagonal_gram_energy(leaf)
    return coefficient * total


def stack_rows(*parts: Any) -> Any:
    """Row blocks of nu inputs (arrays, or on frames (pixels, actions) pairs) one after another."""
    return jax.tree.map(lambda *blocks: jnp.concatenate(blocks), *parts)


def mix_rows(u: jax.Array, ours: Any, theirs: Any) -> Any:
    """u * ours + (1 - u) * theirs per row, ``u`` ``(n, 1)`` broadcast over each part's shape."""
    return jax.tree.map(lambda p, q: _rows(u, p) * p + (1 - _rows(u, p)) * q, ours, theirs)


def _rows(u: jax.Array, like: jax.Array) -> jax.Array:
    return u.reshape((u.shape[0],) + (1,) * (like.ndim - 1))


def split_expert_batches(batch: Batch) -> tuple[Batch, Batch]:
    """The engine's batch of 2B rows as two independent expert batches (even rows, odd rows).

    Interleaving keeps each half balanced across environments under per-environment sampling,
    whose rows come in one block per environment.
    """
    return jax.tree.map(lambda x: x[0::2], batch), jax.tree.map(lambda x: x[1::2], batch)


# --------------------------------------------------------------------------- method


class ValueDICE(NetworkPolicy):
    """ValueDICE; its policy network is the actor g_phi.

    On frames (appendix E) the actor is the CNN and nu is the same CNN with the action joining the
    convolutions' features before its dense layer, nu(x, a) = w . relu(W [conv(x), a] + b); the
    gradient penalty interpolates the stacks as pixels scaled to [0, 1] and the one-hot actions,
    and its norm is over both. The CNNs keep Flax's LeCun initialisation (the orthogonal one is
    the official code's for its Dense layers), and the orthogonal regulariser reaches the
    actor's Dense layers only.
    """

    name = "valuedice"
    Config = ValueDICEConfig
    runs_on_frames = True

    def __init__(self, config: ValueDICEConfig, spec) -> None:
        super().__init__(config, spec)
        spec.observations.check_normalize_states(self.name, config.normalize_states)
        self.nu = spec.observations.encoder(config.hidden_sizes, 1, use_output_bias=False, mlp=OrthogonalMLP)
        self.nu_optimizer = optax.adam(config.learning_rate, eps=config.adam_eps)

    def build_policy_network(self) -> nn.Module:
        return self.spec.observations.encoder(
            self.config.hidden_sizes, self.spec.n_actions, mlp=OrthogonalMLP
        )

    def build_optimizer(self) -> optax.GradientTransformation:
        return optax.adam(self.config.actor_learning_rate, eps=self.config.adam_eps)

    def init(self, key: jax.Array) -> ValueDICEState:
        actor_key, nu_key = jax.random.split(key)
        nu_params = self.nu_params_init(nu_key)
        moments = ObsMoments.empty(self.spec.obs_dim) if self.config.normalize_states else None
        return ValueDICEState(
            self.init_policy(actor_key), TrainState.create(self.nu_optimizer, nu_params), moments
        )

    def phases(self) -> Sequence[Phase]:
        return [Phase("policy", self.config.steps, self.update, 2 * self.config.batch_size)]

    def nu_params_init(self, key: jax.Array) -> Params:
        example = self.nu_input(self.spec.example_input(), jnp.zeros((1, self.spec.n_actions)))
        return self.spec.observations.apply_with_actions(functools.partial(self.nu.init, key), example)

    def nu_input(self, obs: jax.Array, actions: jax.Array) -> Any:
        """nu's input for states ``obs`` and one-hot ``actions``: [x, a], or on frames the pair
        (stacks as pixels scaled to [0, 1], a), so that the penalty can interpolate the pixels."""
        return self.spec.observations.with_actions(obs, actions)

    def nu_values(self, nu_params: Params, inputs: Any) -> jax.Array:
        return self.spec.observations.apply_with_actions(functools.partial(self.nu.apply, nu_params), inputs)[
            :, 0
        ]

    def sample(self, key: jax.Array, logits: jax.Array) -> jax.Array:
        """A straight-through hard Gumbel-softmax action (one-hot forward)."""
        return straight_through_gumbel_softmax(key, logits, self.config.gumbel_temperature)

    def policy_terms(
        self,
        nu_params: Params,
        actor_params: Params,
        expert: Batch,
        keys: tuple[jax.Array, jax.Array],
        scale: jax.Array | float = 1.0,
    ) -> tuple[jax.Array, jax.Array, tuple[jax.Array, jax.Array]]:
        """d_i, nu(x_i, a_0,i) and (a'_i, g(x_i)), with a' ~ GS(w g(x')), a_0 ~ GS(w g(x)).

        g(x_i) is the unscaled actor logits on the expert states, returned for metrics.
        """
        n = len(expert.obs)
        logits = self.policy_network.apply(actor_params, jnp.concatenate([expert.next_obs, expert.obs]))
        next_actions = self.sample(keys[0], scale * logits[:n])
        initial_actions = self.sample(keys[1], scale * logits[n:])
        expert_actions = jax.nn.one_hot(expert.actions, self.spec.n_actions)
        inputs = stack_rows(
            self.nu_input(expert.obs, expert_actions),
            self.nu_input(expert.next_obs, next_actions),
            self.nu_input(expert.obs, initial_actions),
        )
        nu = self.nu_values(nu_params, inputs)
        d = bellman_residual(nu[:n], nu[n : 2 * n], expert.terminated, self.config.gamma)
        return d, nu[2 * n :], (next_actions, logits[n:])

    def penalty_points(
        self,
        actor_params: Params,
        expert: Batch,
        replay: Batch,
        next_actions: jax.Array,
        key: jax.Array,
    ) -> Any:
        """The GP's 2B interpolated points, [x, a] and [x', a'] mixed with the second batch's."""
        sample_key, mix_key = jax.random.split(key)
        replay_next = self.sample(sample_key, self.policy_network.apply(actor_params, replay.next_obs))
        one_hot = lambda a: jax.nn.one_hot(a, self.spec.n_actions)  # noqa: E731
        u = jax.random.uniform(mix_key, (len(expert.obs), 1))
        here = mix_rows(
            u,
            self.nu_input(expert.obs, one_hot(expert.actions)),
            self.nu_input(replay.obs, one_hot(replay.actions)),
        )
        there = mix_rows(
            u, self.nu_input(expert.next_obs, next_actions), self.nu_input(replay.next_obs, replay_next)
        )
        return stack_rows(here, there)

    def losses(
        self,
        nu_params: Params,
        actor_params: Params,
        batch: Batch,
        key: jax.Array,
        step: jax.Array,
    ) -> tuple[tuple[jax.Array, jax.Array], dict[str, jax.Array]]:
        """(nu loss J + 10 GP, actor loss -J + OrthReg) and metrics; -J is the actor's risk, which
        ValueDICE-IRM takes per environment, J_e."""
        expert, replay = split_expert_batches(batch)
        next_key, initial_key, gp_key = jax.random.split(key, 3)
        gamma = self.config.gamma

        def terms(scale):
            return self.policy_terms(nu_params, actor_params, expert, (next_key, initial_key), scale)

        def pooled():  # -J on the whole batch
            d, nu_initial, aux = terms(1.0)
            return -dice_objective(d, nu_initial, gamma), {}, aux

        def env_risks(masks, w):  # -J_g(w), actions drawn from GS(w g(x)); CE_g(w g(x), a)
            d, nu_initial, (next_actions, logits) = terms(w)
            objective = irm.env_log_mean_exp(d, masks) - (1.0 - gamma) * irm.env_means(nu_initial, masks)
            ce = irm.env_cross_entropy(w * logits, expert.actions, masks)
            return ScaledRisk(-objective, ce), (next_actions, logits)

        orth = orthogonal_regularization(actor_params, self.config.orthogonal_reg)
        actor = self.imitation_loss(ImitationRisk(pooled, env_risks, orth), expert.env_ids, step)
        next_actions, logits = actor.aux
        objective = -actor.risk
        points = self.penalty_points(actor_params, expert, replay, next_actions, gp_key)
        gp = gradient_penalty(lambda z: self.nu_values(nu_params, z), points)
        nu_loss = objective + self.config.gradient_penalty * gp
        return (nu_loss, actor.loss), {
            "objective": objective,
            "gradient_penalty": gp,
            "orth_reg": orth,
            "accuracy": (logits.argmax(-1) == expert.actions).mean(),
            **actor.metrics,
        }

    def update(
        self, state: ValueDICEState, batch: Batch, key: jax.Array, step: jax.Array
    ) -> tuple[ValueDICEState, Metrics]:
        moments = state.obs_moments
        if moments is not None:  # normalise with the moments including this batch's rows
            moments = moments.merge(batch.obs)
            mean, scale = moments.mean, moments.scale()
            batch = batch._replace(
                obs=normalize(batch.obs, mean, scale), next_obs=normalize(batch.next_obs, mean, scale)
            )
        (nu, actor), (nu_loss, actor_loss), metrics, _ = optimizer_steps(
            [(self.nu_optimizer, state.nu), (self.optimizer, state.actor)],
            lambda params: self.losses(*params, batch, key, step),
        )
        return ValueDICEState(actor, nu, moments), {"loss": nu_loss, "actor_loss": actor_loss, **metrics}

    def policy_params(self, state: ValueDICEState) -> Params:
        """The actor's parameters, with the observation moments where states are normalised."""
        if state.obs_moments is None:
            return state.actor.params
        moments = state.obs_moments
        return {"actor": state.actor.params, "obs_mean": moments.mean, "obs_scale": moments.scale()}

    def logits(self, params: Params, obs: jax.Array) -> jax.Array:
        """The actor's logits, on observations normalised by the moments in ``params`` if kept."""
        if not self.config.normalize_states:
            return self.policy_network.apply(params, obs)
        return self.policy_network.apply(
            params["actor"], normalize(obs, params["obs_mean"], params["obs_scale"])
        )


@dataclass(frozen=True)
class ValueDICEIRMConfig(ValueDICEConfig, irm.IRMConfig):
    """ValueDICE-IRM: ValueDICE's hyperparameters plus IRM-v1's.

    ``irm_penalty`` defaults to "risk" (the penalty on J_e, reference section 6.6); "ce" is the
    cheaper CE-based alternative, which adds a supervised signal ValueDICE does not use.
    """

    irm_penalty: str = "risk"


class ValueDICEIRM(irm.IRM, ValueDICE):
    """ValueDICE whose actor is trained on the IRM-v1 objective over per-environment J_e."""

    name = "valuedice-irm"
    Config = ValueDICEIRMConfig
