"""Invariant Causal Imitation Learning (Bica, Jarrett, van der Schaar, NeurIPS 2021), section 4.

Modules (2x64 ELU MLPs, appendix E; representation size ``rep_size``):

    s_t = phi(x_t)                       shared causal encoder
    eta_t = mu^e(x_t)                    noise encoder of environment e
    s_hat_{t+1} = g_s(s_t, a_t)          causal dynamics
    eta_hat_{t+1} = g_eta^e(eta_t, a_t)  noise dynamics of environment e
    x_hat_{t+1} = psi(s_hat, eta_hat)    observation decoder
    c_s(s)                               environment classifier (logits over training envs)
    T(s, eta)                            MINE statistics network
    pi(a | s)                            the policy, on the causal representation only
    E(x)                                 energy model of expert observations (2x64 ReLU), pre-trained

On frame stacks (BeamRider, appendix E) phi and mu^e are the pixel CNN (``FrameCNN``) and psi is
the transposed-convolution decoder (``FrameDecoder``) predicting the next stack in pixels scaled to
[0, 1]; the other networks are as on vectors. The paper does not say what E sees on BeamRider: here
it is the MLP on the newest frame of the stack, average-pooled ``ebm_frame_pool`` times (42x42 by
default). Langevin chains in the full 4x84x84 stack through a CNN cost 100 CNN gradients per energy
update (about as much as the whole policy phase); the newest frame carries what the expert's state
distribution is about (the ship, the beams, the enemies), and pooling by 2 keeps sprites a few
pixels wide.

The per-environment modules mu^e and g_eta^e are stacked parameters (leading environment axis);
every sample is routed to its own environment's modules by its env id, inside one jitted update.

Training runs two phases over one state pytree: "energy" (Algorithm 1: E pre-trained by persistent
contrastive divergence, ``ebm_steps`` updates) and "policy" (Algorithm 2, ``steps`` updates; E is
frozen). Each policy update forms the loss terms of Algorithm 2 on a pooled mini-batch, sums them
under a stop-gradient structure such that one backward pass gives every parameter group exactly
the gradient Algorithm 2 assigns it, and takes one Adam step:

    theta_s        <- grad (L_inv + L_dyn + L_mi + L_pi)
    theta_gs, psi  <- grad L_dyn
    theta_eta^e    <- grad (L_dyn + L_mi)
    theta_geta^e   <- grad L_dyn
    theta_pi       <- grad (L_pi + L_energy)
    theta_c        <- grad L_c        (CE of c_s(stop_grad(phi(x))) against env ids)
    theta_m        <- ascends L_mi    (on stop-gradient representations)

``quirks="official"`` reproduces the official code (reference section 7): the MI and energy terms
give no gradient (they are still computed and logged, and MINE is still trained), the EBM's
Langevin chains *ascend* the energy and its parameter gradient is clipped to norm 0.1, L_dyn is the
per-element mean squared error (``nn.MSELoss``), L_inv is mean(p log p) over batch x environments
(the paper's -H scaled by 1/|E|), and phi and pi take a second Adam step (separate moments) on the
same gradients. The official code's MINE (Adam 1e-4, EMA-corrected bias) only changes the logged
estimate and is not reproduced.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from icil.errors import IcilError
from icil.methods import energy as ebm
from icil.methods import mine
from icil.methods.gumbel import straight_through_gumbel_softmax
from icil.methods.method import Batch, DataSpec, Method, MethodConfig, Metrics, Params, Phase
from icil.methods.nets import MLP
from icil.methods.train_state import Optimizer, Successive, TrainState, clip_grad_norm, optimizer_step

QUIRKS = ("paper", "official")
DYN_SCALES = ("raw", "standardized")
MIN_DYN_VARIANCE = 1e-3  # a dimension that barely moves in a batch is not weighted more than 1/1e-3
REP_NORMS = ("none", "layer")
REP_NORM_EPS = 1e-6  # as in a LayerNorm: a representation with all dimensions equal stays finite
DYNAMICS_NETS = ("g_s", "g_eta", "psi")
"""The networks that only L_dyn trains; ``dyn_learning_rate`` sets their Adam's learning rate."""
POLICY_NETS = ("phi", "pi")
"""The networks that act (pi on phi's representation); the official quirks step them twice."""

sg = jax.lax.stop_gradient


@dataclass(frozen=True)
class ICILConfig(MethodConfig):
    """ICIL hyperparameters (appendix E; clinical: rep_size 32, ebm_chain_steps 50, ebm_batch_size 128,
    ebm_learning_rate 5e-4).

    ``use_inv``, ``use_dyn``, ``use_mi`` and ``use_energy`` switch a loss term's gradient off (figure 5's
    ablations); a switched-off term is still computed and logged, and c_s and T are still trained.
    ``inv_weight``, ``dyn_weight``, ``mi_weight`` and ``energy_weight`` are the lambdas of
    L = L_pi + l_inv L_inv + l_dyn L_dyn + l_mi L_mi + l_energy L_energy (all 1 in the paper).
    """

    rep_size: int = 16
    inv_weight: float = 1.0
    dyn_weight: float = 1.0
    mi_weight: float = 1.0
    energy_weight: float = 1.0
    use_inv: bool = True
    use_dyn: bool = True
    use_mi: bool = True
    use_energy: bool = True
    quirks: str = "paper"
    dyn_scale: str = "raw"
    """``standardized`` divides each dimension of L_dyn's squared error by its variance in the batch,
    so that a spurious copy with a large spread does not outweigh the rest (not in the paper)."""
    rep_norm: str = "none"
    """``layer`` standardizes each representation s = phi(x) and eta = mu^e(x) over its own
    dimensions (a LayerNorm without learned scale or shift; ``normalize_representation``), so that
    no loss can grow their scale (not in the paper; docs/icil-divergence.md)."""
    dyn_learning_rate: float = 0.0
    """The learning rate of g_s, g_eta and psi (``DYNAMICS_NETS``), in an Adam of their own; 0 (the
    paper): ``learning_rate``, one Adam for every network. L_dyn is a regression whose gradient
    vanishes as it fits, so Adam's steps on it become unstable at rates that suit the policy
    (docs/icil-divergence.md)."""
    gumbel_temperature: float = 1.0
    ebm_steps: int = 1000
    ebm_batch_size: int = 64
    ebm_learning_rate: float = 1e-3
    ebm_hidden_sizes: tuple[int, ...] = (64, 64)
    ebm_chain_steps: int = 100
    ebm_step_size: float = 0.01
    ebm_noise: float = 0.01
    ebm_buffer_size: int = 10_000
    ebm_reinit_prob: float = 0.05
    ebm_frame_pool: int = 2
    """On frames: the energy model sees the stack's newest frame average-pooled by this factor."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.quirks not in QUIRKS:
            raise IcilError(f"config field 'quirks' must be one of {', '.join(QUIRKS)}, got {self.quirks!r}")
        if self.dyn_scale not in DYN_SCALES:
            raise IcilError(
                f"config field 'dyn_scale' must be one of {', '.join(DYN_SCALES)}, got {self.dyn_scale!r}"
            )
        if self.rep_norm not in REP_NORMS:
            raise IcilError(
                f"config field 'rep_norm' must be one of {', '.join(REP_NORMS)}, got {self.rep_norm!r}"
            )
        for name in (
            "rep_size",
            "ebm_steps",
            "ebm_batch_size",
            "ebm_chain_steps",
            "ebm_buffer_size",
            "ebm_frame_pool",
        ):
            if getattr(self, name) < 1:
                raise IcilError(f"config field '{name}' must be at least 1, got {getattr(self, name)}")
        for name in ("ebm_learning_rate", "ebm_step_size", "gumbel_temperature"):
            if not getattr(self, name) > 0:
                raise IcilError(f"config field '{name}' must be positive, got {getattr(self, name)}")
        for name in ("inv_weight", "dyn_weight", "mi_weight", "energy_weight"):
            if not 0 <= getattr(self, name) < float("inf"):
                raise IcilError(f"config field '{name}' must be non-negative, got {getattr(self, name)}")
        if not 0 <= self.dyn_learning_rate < float("inf"):
            raise IcilError(
                "config field 'dyn_learning_rate' must be 0 (learning_rate's) or a positive finite number, "
                f"got {self.dyn_learning_rate}"
            )
        if not self.ebm_noise >= 0:
            raise IcilError(f"config field 'ebm_noise' must be non-negative, got {self.ebm_noise}")
        if not 0 <= self.ebm_reinit_prob <= 1:
            raise IcilError(f"config field 'ebm_reinit_prob' must be in [0, 1], got {self.ebm_reinit_prob}")
        if not self.ebm_hidden_sizes or min(self.ebm_hidden_sizes) < 1:
            raise IcilError(
                f"config field 'ebm_hidden_sizes' must be positive sizes, got {self.ebm_hidden_sizes}"
            )

    @property
    def official(self) -> bool:
        return self.quirks == "official"


class ICILState(NamedTuple):
    """One run: the trainable networks with their Adam state, and the energy model's training state."""

    nets: TrainState  # params: a dict of every trainable network's parameters
    energy: ebm.EnergyTrainState


# --------------------------------------------------------------------------- loss terms


def policy_loss(logits: jax.Array, actions: jax.Array) -> jax.Array:
    """L_pi = 1/N sum_i CrossEntropy(pi(. | phi(x_i)), a_i)   (paper eq. 5, Algorithm 2)."""
    return optax.softmax_cross_entropy_with_integer_labels(logits, actions).mean()


def invariance_loss(env_logits: jax.Array, scale_by_envs: bool = False) -> jax.Array:
    """L_inv = 1/N sum_i -H(c_s(phi(x_i)))   (paper eq. 1, Algorithm 2).

    Minimising it maximises the entropy of the environment classifier on the causal
    representation. ``scale_by_envs`` divides by the number of environments (the official code's
    ``mean(p log p)`` over batch x environments).
    """
    log_p = jax.nn.log_softmax(env_logits, axis=-1)
    neg_entropy = jnp.sum(jnp.exp(log_p) * log_p, axis=-1)
    loss = neg_entropy.mean()
    return loss / env_logits.shape[-1] if scale_by_envs else loss


def env_classifier_loss(env_logits: jax.Array, env_ids: jax.Array) -> jax.Array:
    """L_c = 1/N sum_i CrossEntropy(c_s(phi(x_i)), e_i)   (Algorithm 2, on stop_grad(phi(x)))."""
    return optax.softmax_cross_entropy_with_integer_labels(env_logits, env_ids).mean()


def dynamics_loss(
    next_obs: jax.Array, predicted: jax.Array, per_element_mean: bool = False, standardized: bool = False
) -> jax.Array:
    """L_dyn = 1/N sum_i || x_{i+1} - psi(g_s(phi(x_i), a_i), g_eta^{e_i}(mu^{e_i}(x_i), a_i)) ||^2
    (paper eq. 2, Algorithm 2; a frame stack's norm runs over all its pixels). ``per_element_mean``
    also averages over dimensions (``nn.MSELoss``); ``standardized`` divides dimension j by
    Var_batch(x_{t+1, j}) (at least ``MIN_DYN_VARIANCE``)."""
    squared = (next_obs - predicted) ** 2
    if standardized:
        squared = squared / sg(jnp.maximum(next_obs.var(axis=0), MIN_DYN_VARIANCE))
    squared = squared.reshape(squared.shape[0], -1)
    return squared.mean() if per_element_mean else squared.sum(axis=-1).mean()


def normalize_representation(z: jax.Array, kind: str) -> jax.Array:
    """A representation as the networks downstream of it see it: unchanged (``none``, the paper), or
    (``layer``) each row standardized over its dimensions, (z - mean(z)) / sqrt(var(z) + eps).

    Nothing in L fixes the scale of s or eta: pi, c_s, T, g_s and g_eta absorb any scale, and L_mi
    (T saturates) and L_inv reward growth. Measured on CartPole (docs/icil-divergence.md), |eta|
    grows from 1 to hundreds; the curvature of L_dyn in g_s's and g_eta's first layers grows with
    the square of their inputs, and at learning rates of 3.6e-3 to 9e-3 Adam's steps then blow the
    decoder up. ``layer`` pins every row's norm at sqrt(rep_size).
    """
    if kind == "none":
        return z
    centred = z - z.mean(axis=-1, keepdims=True)
    return centred * jax.lax.rsqrt(jnp.mean(centred**2, axis=-1, keepdims=True) + REP_NORM_EPS)


def mutual_information_loss(
    network: MLP, params: Any, s: jax.Array, eta: jax.Array, permutation: jax.Array
) -> jax.Array:
    """L_mi = 1/N sum_i T(phi(x_i), mu^{e_i}(x_i)) - log 1/N sum_i exp T(phi(x_i), mu^{e_k(i)}(x_k(i)))
    (paper eqs. 3-4, Algorithm 2; kappa a uniform permutation; the Donsker-Varadhan MINE bound)."""
    return mine.mine_estimate(network, params, s, eta, permutation)


def energy_loss(energies: jax.Array) -> jax.Array:
    """L_energy = 1/N sum_i E(psi(g_s(phi(x_i), a_bar_i), g_eta^{e_i}(mu^{e_i}(x_i), a_bar_i)))
    with a_bar_i ~ GumbelSoftmax(pi(. | phi(x_i)))   (paper eq. 6, Algorithm 2)."""
    return energies.mean()


# --------------------------------------------------------------------------- routing


def apply_per_env(network: Any, stacked_params: Params, inputs: jax.Array, env_ids: jax.Array) -> jax.Array:
    """``network`` with environment ``env_ids[i]``'s parameters on row ``inputs[i]``.

    ``stacked_params`` has a leading environment axis. All environments' modules run on the whole
    batch and each row keeps its own environment's output through a one-hot mask, so a sample's
    gradient reaches only its own environment's parameters. On vectors the environments are one
    vmapped (batched) matmul per layer: measured on a 2x64 MLP, 2 environments, 10 vmapped runs
    (forward + backward), 117 us per run, against 119 us for a gather of the outputs and 385 us for
    gathering per-sample weights by env id. On frames they are a loop: a vmapped CNN becomes a
    grouped convolution, which XLA's CPU backend differentiates 3.5x slower than two plain ones.
    """
    if inputs.ndim > 2:
        n_envs = jax.tree.leaves(stacked_params)[0].shape[0]
        outputs = jnp.stack(
            [network.apply(jax.tree.map(lambda p, e=e: p[e], stacked_params), inputs) for e in range(n_envs)]
        )
    else:
        outputs = jax.vmap(network.apply, in_axes=(0, None))(stacked_params, inputs)  # (E, N, out)
    mask = jax.nn.one_hot(env_ids, outputs.shape[0], dtype=outputs.dtype).T  # (E, N)
    return jnp.einsum("en,eno->no", mask, outputs)


_TRUNCATED_NORMAL_STD = 0.87962566103423978
"""Standard deviation of a unit normal truncated to [-2, 2] (as in ``jax.nn.initializers``)."""


def init_dense_params(templates: Any, key: jax.Array) -> Any:
    """Parameters shaped like ``templates`` (trees of Flax ``Dense``, ``Conv`` and ``ConvTranspose``
    params, possibly stacked on a leading axis), with Flax's defaults: LeCun-normal kernels (a normal
    truncated to [-2, 2], scaled to std sqrt(1 / fan_in)) and zero biases.

    All kernels come from one draw: compiling one random draw takes a fraction of a second, where
    Flax's ``init`` compiles one per layer (about 10 s for ICIL's 30 layers on a 2-core CPU).
    """
    paths, treedef = jax.tree_util.tree_flatten_with_path(templates)
    kernels = [leaf for path, leaf in paths if _is_kernel(path)]
    draw = jax.random.truncated_normal(key, -2.0, 2.0, (sum(leaf.size for leaf in kernels),))
    values, offset = [], 0
    for path, leaf in paths:
        if _is_kernel(path):
            scale = (1.0 / _fan_in(leaf.shape)) ** 0.5 / _TRUNCATED_NORMAL_STD
            values.append((draw[offset : offset + leaf.size].reshape(leaf.shape) * scale).astype(leaf.dtype))
            offset += leaf.size
        else:
            values.append(jnp.zeros(leaf.shape, leaf.dtype))
    return jax.tree_util.tree_unflatten(treedef, values)


def _is_kernel(path: tuple) -> bool:
    last = path[-1]
    name = getattr(last, "key", getattr(last, "name", None))
    if name not in ("kernel", "bias"):
        raise IcilError(
            f"cannot initialise parameter {jax.tree_util.keystr(path)}: not a layer's kernel or bias"
        )
    return name == "kernel"


def _fan_in(shape: tuple[int, ...]) -> int:
    """A kernel's inputs per output: a dense kernel ``(in, out)`` its input axis; a 2-D (transposed)
    convolution's ``(kh, kw, in, out)`` its window times its input channels. Counted from the end, so
    that a stacked leading axis is not."""
    return shape[-2] if len(shape) <= 3 else math.prod(shape[-4:-1])


# --------------------------------------------------------------------------- the method


class ICIL(Method):
    name = "icil"
    Config = ICILConfig
    needs_every_env = True  # noise encoders mu_e and dynamics g_eta_e per training environment
    runs_on_frames = True
    frame_block = 1  # one update holds 5 CNN passes and 2 decoder passes: little to gain from unrolling

    def __init__(self, config: ICILConfig, spec: DataSpec) -> None:
        super().__init__(config, spec)
        hidden, rep, observations = config.hidden_sizes, config.rep_size, spec.observations
        observations.check_energy_pool(config.ebm_frame_pool)
        self.phi = observations.encoder(hidden, rep)
        self.mu = observations.encoder(hidden, rep)
        self.g_s = MLP(hidden, rep)
        self.g_eta = MLP(hidden, rep)
        self.psi = observations.decoder(hidden)
        self.c_s = MLP(hidden, spec.n_envs)
        self.T = mine.statistics_network(hidden)
        self.pi = MLP(hidden, spec.n_actions)
        self.energy_net = ebm.energy_network(config.ebm_hidden_sizes)
        self.optimizer = network_optimizer(config)
        adam = optax.adam(config.ebm_learning_rate)
        # The official code clips the energy model's gradient to global norm 0.1; the paper does not.
        self.ebm_optimizer = optax.chain(clip_grad_norm(0.1), adam) if config.official else adam
        self.pcd = ebm.PCDSettings(
            chain_steps=config.ebm_chain_steps,
            step_size=config.ebm_step_size,
            noise_scale=config.ebm_noise,
            reinit_prob=config.ebm_reinit_prob,
            ascent=config.official,
            start_range=observations.sample_range,
        )

    # ---------------------------------------------------------------- init

    @property
    def energy_dim(self) -> int:
        """The size of what the energy model sees (``energy_view``)."""
        return self.spec.observations.energy_dim(self.config.ebm_frame_pool)

    def param_templates(self) -> dict[str, Any]:
        """Shapes of every network's parameters (``nets``) and the energy model's (``energy``)."""
        a, r, n_envs = self.spec.n_actions, self.config.rep_size, self.spec.n_envs
        key = jax.random.PRNGKey(0)
        obs = self.spec.example_input()

        def vector(width: int) -> jax.Array:
            return jnp.zeros((1, width))

        def shapes(network: Any, example: jax.Array, copies: int | None = None) -> Any:
            def init(k):
                return network.init(k, example)

            if copies is None:
                return jax.eval_shape(init, key)
            return jax.eval_shape(jax.vmap(init), jax.random.split(key, copies))

        nets = {
            "phi": shapes(self.phi, obs),
            "mu": shapes(self.mu, obs, n_envs),
            "g_s": shapes(self.g_s, vector(r + a)),
            "g_eta": shapes(self.g_eta, vector(r + a), n_envs),
            "psi": shapes(self.psi, vector(2 * r)),
            "c_s": shapes(self.c_s, vector(r)),
            "T": shapes(self.T, vector(2 * r)),
            "pi": shapes(self.pi, vector(r)),
        }
        return {"nets": nets, "energy": shapes(self.energy_net, vector(self.energy_dim))}

    def observation_target(self, obs: jax.Array) -> jax.Array:
        """Observations in psi's output units: frames as pixels scaled to [0, 1]."""
        return self.spec.observations.as_float(obs)

    def energy_view(self, obs: jax.Array) -> jax.Array:
        """What the energy model sees: the observation vector, or a stack's newest frame in [0, 1]
        average-pooled by ``ebm_frame_pool`` and flattened. Takes uint8 stacks and psi's outputs."""
        return self.spec.observations.energy_view(obs, self.config.ebm_frame_pool)

    def init_nets(self, key: jax.Array) -> dict[str, Params]:
        """Fresh parameters of every trainable network (per-environment ones stacked)."""
        return init_dense_params(self.param_templates()["nets"], key)

    def init(self, key: jax.Array) -> ICILState:
        return _compiled_init(type(self), self.config, self.spec)(key)

    def _init(self, key: jax.Array) -> ICILState:
        param_key, buffer_key = jax.random.split(key)
        params = init_dense_params(self.param_templates(), param_key)
        energy = ebm.EnergyTrainState(
            TrainState.create(self.ebm_optimizer, params["energy"]),
            ebm.init_replay_buffer(
                buffer_key, self.config.ebm_buffer_size, self.energy_dim, *self.pcd.start_range
            ),
        )
        return ICILState(TrainState.create(self.optimizer, params["nets"]), energy)

    @staticmethod
    def _policy_part(tree: dict[str, Any]) -> dict[str, Any]:
        return {name: tree[name] for name in POLICY_NETS}

    def phases(self) -> Sequence[Phase]:
        return [
            Phase("energy", self.config.ebm_steps, self.update_energy, self.config.ebm_batch_size),
            Phase("policy", self.config.steps, self.update, self.config.batch_size),
        ]

    # ---------------------------------------------------------------- energy pre-training

    def update_energy(
        self, state: ICILState, batch: Batch, key: jax.Array, step: jax.Array
    ) -> tuple[ICILState, Metrics]:
        """Algorithm 1 on expert observations; every other network is left untouched."""
        energy, metrics = ebm.pcd_update(
            self.energy_net, self.ebm_optimizer, self.pcd, state.energy, self.energy_view(batch.obs), key
        )
        return state._replace(energy=energy), metrics

    # ---------------------------------------------------------------- policy phase

    def loss_terms(
        self, nets: dict[str, Params], energy_params: Params, batch: Batch, key: jax.Array
    ) -> tuple[dict[str, jax.Array], dict[str, jax.Array]]:
        """The loss terms of Algorithm 2, each under the stop-gradient structure of the update.

        Differentiating term ``k`` with respect to ``nets`` gives exactly the gradient that
        Algorithm 2 gives each parameter group from that term (``mi``'s gradient on T is the
        negated one: T ascends L_mi); their sum is the update's loss. Returns the terms and extra
        metrics.
        """
        cfg = self.config
        gumbel_key, perm_key = jax.random.split(key)
        x, a, env_ids = batch.obs, batch.actions, batch.env_ids
        a_onehot = jax.nn.one_hot(a, self.spec.n_actions, dtype=jnp.float32)

        s = normalize_representation(self.phi.apply(nets["phi"], x), cfg.rep_norm)
        eta = normalize_representation(apply_per_env(self.mu, nets["mu"], x, env_ids), cfg.rep_norm)

        # L_pi: phi and pi.
        logits = self.pi.apply(nets["pi"], s)
        l_pi = policy_loss(logits, a)

        # L_inv: phi only (the classifier is a constant here); L_c: the classifier only.
        l_inv = invariance_loss(self.c_s.apply(sg(nets["c_s"]), s), scale_by_envs=cfg.official)
        env_logits = self.c_s.apply(nets["c_s"], sg(s))
        l_c = env_classifier_loss(env_logits, env_ids)

        # L_dyn: phi, g_s, psi, mu^e, g_eta^e.
        s_next = self.g_s.apply(nets["g_s"], jnp.concatenate([s, a_onehot], axis=-1))
        eta_next = apply_per_env(
            self.g_eta, nets["g_eta"], jnp.concatenate([eta, a_onehot], axis=-1), env_ids
        )
        x_next = self.psi.apply(nets["psi"], jnp.concatenate([s_next, eta_next], axis=-1))
        l_dyn = dynamics_loss(
            self.observation_target(batch.next_obs),
            x_next,
            per_element_mean=cfg.official,
            standardized=cfg.dyn_scale == "standardized",
        )

        # L_mi: phi and mu^e descend it, T ascends it (on stop-gradient reps when switched off).
        mi_grad = cfg.use_mi and not cfg.official
        s_mi, eta_mi = (s, eta) if mi_grad else (sg(s), sg(eta))
        permutation = jax.random.permutation(perm_key, x.shape[0])
        l_mi = mutual_information_loss(self.T, mine.reverse_gradient(nets["T"]), s_mi, eta_mi, permutation)

        # L_energy: pi only. The action is a straight-through Gumbel-softmax sample of pi(sg(s));
        # the dynamics, decoder and energy model are constants for this term.
        frozen = sg({k: nets[k] for k in ("g_s", "g_eta", "psi")})
        s_c, eta_c = sg(s), sg(eta)
        a_bar = straight_through_gumbel_softmax(
            gumbel_key, self.pi.apply(nets["pi"], s_c), cfg.gumbel_temperature
        )
        s_bar = self.g_s.apply(frozen["g_s"], jnp.concatenate([s_c, a_bar], axis=-1))
        eta_bar = apply_per_env(
            self.g_eta, frozen["g_eta"], jnp.concatenate([eta_c, a_bar], axis=-1), env_ids
        )
        x_bar = self.psi.apply(frozen["psi"], jnp.concatenate([s_bar, eta_bar], axis=-1))
        l_energy = energy_loss(ebm.energy_values(self.energy_net, sg(energy_params), self.energy_view(x_bar)))

        terms = {
            "pi": l_pi,
            "inv": l_inv if cfg.use_inv else sg(l_inv),
            "dyn": l_dyn if cfg.use_dyn else sg(l_dyn),
            "mi": l_mi,
            "energy": l_energy if cfg.use_energy and not cfg.official else sg(l_energy),
            "env_classifier": l_c,
        }
        extra = {
            "accuracy": (logits.argmax(-1) == a).mean(),
            "env_accuracy": (env_logits.argmax(-1) == env_ids).mean(),
        }
        return terms, extra

    def update(
        self, state: ICILState, batch: Batch, key: jax.Array, step: jax.Array
    ) -> tuple[ICILState, Metrics]:
        """One ICIL update (Algorithm 2): one backward pass, one Adam step (two for phi, pi if official)."""

        cfg = self.config
        weights = {
            "inv": cfg.inv_weight,
            "dyn": cfg.dyn_weight,
            "mi": cfg.mi_weight,
            "energy": cfg.energy_weight,
        }

        def total_loss(nets):
            terms, extra = self.loss_terms(nets, state.energy.model.params, batch, key)
            return sum(weights.get(name, 1.0) * value for name, value in terms.items()), (terms, extra)

        nets, _, (terms, extra), _ = optimizer_step(self.optimizer, state.nets, total_loss)
        metrics = {f"loss_{name}": value for name, value in terms.items()} | extra
        return state._replace(nets=nets), metrics

    # ---------------------------------------------------------------- acting

    def policy_params(self, state: ICILState) -> Params:
        return self._policy_part(state.nets.params)

    def logits(self, params: Params, obs: jax.Array) -> jax.Array:
        s = normalize_representation(self.phi.apply(params["phi"], obs), self.config.rep_norm)
        return self.pi.apply(params["pi"], s)


def network_optimizer(config: ICILConfig) -> Optimizer:
    """The optimiser of the trainable networks (a dict of them): Adam at ``learning_rate``, or with
    ``dyn_learning_rate`` set, the dynamics networks in an Adam of their own at that rate (Adam is
    per parameter, so each group steps as it would alone). With the official quirks, phi and pi
    (``POLICY_NETS``, no dynamics networks) then take a second step on the same gradients, by an
    Adam at ``learning_rate`` with moments of its own, the other networks frozen in it."""
    adam = optax.adam(config.learning_rate)
    if config.dyn_learning_rate:

        def groups(nets: dict[str, Any]) -> dict[str, Any]:
            return {
                name: jax.tree.map(lambda _, n=name: "dynamics" if n in DYNAMICS_NETS else "rest", params)
                for name, params in nets.items()
            }

        adam = optax.multi_transform({"dynamics": optax.adam(config.dyn_learning_rate), "rest": adam}, groups)
    if not config.official:
        return adam

    def policy_or_frozen(nets: dict[str, Any]) -> dict[str, str]:
        return {name: "policy" if name in POLICY_NETS else "frozen" for name in nets}

    second = {"policy": optax.adam(config.learning_rate), "frozen": optax.set_to_zero()}
    return Successive((adam, optax.multi_transform(second, policy_or_frozen)))


@functools.lru_cache(maxsize=32)
def _compiled_init(method_type: type[ICIL], config: ICILConfig, spec: DataSpec) -> Callable:
    """``init`` compiled once per method config and data spec, shared by every instance."""
    return jax.jit(method_type(config, spec)._init)
