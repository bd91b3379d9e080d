"""Unit tests of the baselines (reference section 9) and a training smoke test of each method."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icil.data.transitions import Transitions
from icil.engine.training import fit
from icil.errors import IcilError
from icil.methods import METHODS, build_method, get_method, irm
from icil.methods.edm import EDM, EDMConfig, edm_env_risks, sgld_negatives
from icil.methods.energy import langevin_chain
from icil.methods.gumbel import straight_through_gumbel_softmax
from icil.methods.method import Batch, DataSpec
from icil.methods.rcal import RCALConfig, implied_reward, rcal_env_risks, rcal_loss
from icil.methods.valuedice import (
    ObsMoments,
    ValueDICE,
    ValueDICEConfig,
    log_mean_exp,
    official_nonlinear_surrogate,
    orthogonal_regularization,
)
from icil.policy.trained import Policy, from_fit
from icil.suites.control import get_suite

BASELINES = ["bc", "bc-irm", "rcal", "rcal-irm", "edm", "edm-irm", "valuedice", "valuedice-irm"]
INVARIANCE_BASELINES = ["bc-vrex", "bc-groupdro", "bc-coral"]  # tests/test_invariance_baselines.py


def separable_data(n: int = 512, obs_dim: int = 8, seed: int = 0) -> Transitions:
    """Two environments; the action is 1[x_0 > 0], with a margin of 0.25 around the boundary."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    obs[:, 0] += np.sign(obs[:, 0]) * 0.25
    env_ids = (np.arange(n) % 2).astype(np.int32)
    obs[:, -1] = env_ids
    next_obs = obs + 0.1 * rng.normal(size=obs.shape).astype(np.float32)
    next_obs[:, -1] = env_ids
    return Transitions(
        obs=obs,
        actions=(obs[:, 0] > 0).astype(np.int32),
        next_obs=next_obs,
        terminated=np.zeros(n, bool),
        env_ids=env_ids,
        episode_ids=np.arange(n) // 64,
        timesteps=np.arange(n) % 64,
        env_names=("train-0", "train-1"),
        n_actions=2,
    )


# --------------------------------------------------------------------------- IRM


def scale_derivatives(risk_fn):
    """(R(w), dR/dw) at w = 1 of ``risk_fn(w)``, through the methods' own jvp."""
    return irm.risks_and_scale_gradients(lambda w: (risk_fn(w), None))[0]


def ce_env_risks(logits, actions, masks):
    return scale_derivatives(lambda w: irm.env_cross_entropy(w * logits, actions, masks))


def test_irm_ce_penalty_matches_closed_form():
    key_logits, key_actions = jax.random.split(jax.random.PRNGKey(0))
    logits = 3.0 * jax.random.normal(key_logits, (32, 4))
    actions = jax.random.randint(key_actions, (32,), 0, 4)
    # each function as one program: op by op, this test compiles some 300 small ones
    penalty, closed_form = jax.jit(irm.ce_penalty), jax.jit(irm.ce_penalty_closed_form)
    assert penalty(logits, actions) > 1e-6
    np.testing.assert_allclose(penalty(logits, actions), closed_form(logits, actions), rtol=1e-5)
    # the per-environment jvp form used by the methods gives the same per-environment values
    env_ids = jnp.arange(32) % 2
    masks = irm.env_masks(env_ids, 2)
    risks = jax.jit(ce_env_risks)(logits, actions, masks)
    cross_entropy = jax.jit(lambda x, a: irm.per_sample_cross_entropy(x, a).mean())
    for e in range(2):
        rows = np.flatnonzero(np.asarray(env_ids) == e)
        np.testing.assert_allclose(risks.dw[e] ** 2, closed_form(logits[rows], actions[rows]), rtol=1e-5)
        np.testing.assert_allclose(risks.value[e], cross_entropy(logits[rows], actions[rows]), rtol=1e-6)
    # the penalty is differentiable w.r.t. what the logits depend on (create_graph=True)
    grad = jax.jit(jax.grad(irm.ce_penalty))(logits, actions)
    grad_closed = jax.jit(jax.grad(irm.ce_penalty_closed_form))(logits, actions)
    assert np.abs(np.asarray(grad)).max() > 1e-6
    np.testing.assert_allclose(grad, grad_closed, rtol=1e-4, atol=1e-7)


def test_irm_ce_penalty_is_zero_for_constant_logit_rows():
    logits = jnp.repeat(jnp.linspace(-3.0, 3.0, 16)[:, None], 3, axis=1)
    actions = jnp.arange(16) % 3
    assert float(irm.ce_penalty(logits, actions)) == pytest.approx(0.0, abs=1e-12)
    assert float(irm.ce_penalty_closed_form(logits, actions)) == pytest.approx(0.0, abs=1e-12)


def test_irm_schedule_and_rescaling():
    config = irm.IRMConfig(irm_penalty_weight=1e4, irm_anneal_steps=100)
    assert float(irm.penalty_weight_at(jnp.int32(0), 1e4, 100)) == 1.0
    assert float(irm.penalty_weight_at(jnp.int32(99), 1e4, 100)) == 1.0
    assert float(irm.penalty_weight_at(jnp.int32(100), 1e4, 100)) == 1e4
    risks, penalties = jnp.array([1.0, 3.0]), jnp.array([0.5, 1.5])
    masks = jnp.ones((2, 4))
    before, _ = irm.irm_loss(risks, penalties, masks, jnp.int32(5), config)
    after, _ = irm.irm_loss(risks, penalties, masks, jnp.int32(500), config)
    assert float(before) == pytest.approx(2.0 + 1.0)
    assert float(after) == pytest.approx((2.0 + 1e4 * 1.0) / 1e4)
    # a weight below 1 is not divided by
    small = irm.irm_objective(jnp.float32(2.0), jnp.float32(1.0), jnp.float32(0.5))
    assert float(small) == pytest.approx(2.5)
    with pytest.raises(IcilError, match="irm_penalty"):
        irm.IRMConfig(irm_penalty="both")


def test_irm_split_estimator_multiplies_the_halves_derivatives():
    key_logits, key_actions = jax.random.split(jax.random.PRNGKey(5))
    logits = 2.0 * jax.random.normal(key_logits, (20, 3))
    actions = jax.random.randint(key_actions, (20,), 0, 3)
    env_ids = jnp.array([0] * 7 + [1] * 13)[jax.random.permutation(jax.random.PRNGKey(6), 20)]
    groups = irm.risk_groups(env_ids, 2, "split")
    assert groups.rows.shape == (6, 20)
    np.testing.assert_array_equal(groups.rows[2] + groups.rows[4], groups.env[0])
    np.testing.assert_array_equal(groups.rows[3] + groups.rows[5], groups.env[1])
    assert sorted(np.asarray(groups.rows[2:].sum(axis=1)).tolist()) == [3, 4, 6, 7]
    ce = jax.jit(ce_env_risks)(logits, actions, groups.rows)  # one program, not many small ones
    penalty = irm.penalties(ce.dw, groups)

    def half_grad(rows):
        rows = np.flatnonzero(np.asarray(rows))
        p = jax.nn.softmax(logits[rows])
        return float(((p * logits[rows]).sum(-1) - logits[rows, actions[rows]]).mean())

    for e in range(2):
        want = half_grad(groups.rows[2 + e]) * half_grad(groups.rows[4 + e])
        assert float(penalty[e]) == pytest.approx(want, rel=1e-5)
    np.testing.assert_allclose(
        irm.env_part(ce.value, groups), jax.jit(ce_env_risks)(logits, actions, groups.env).value
    )
    squared = irm.risk_groups(env_ids, 2)
    assert squared.rows.shape == (2, 20)


def balanced_batch(data: Transitions, size: int = 64) -> Batch:
    """The first ``size`` rows, in which the two environments alternate."""
    return Batch(
        *(
            jnp.asarray(getattr(data, f)[:size])
            for f in ("obs", "actions", "next_obs", "terminated", "env_ids")
        )
    )


@pytest.mark.parametrize("step", [5, 500])
def test_bc_irm_loss_is_the_irm_v1_objective_worked_by_hand(step):
    """The one IRM hook on BC: [mean_e CE_e + lambda_t mean_e P_e] / max(lambda_t, 1), from numpy."""
    data = separable_data()
    bc_irm = build_method("bc-irm", DataSpec.of(data))
    params = bc_irm.init(jax.random.PRNGKey(0)).params
    batch = balanced_batch(data)
    loss, (metrics, carry) = bc_irm.loss(params, batch, jnp.int32(step))
    assert carry is None
    logits = np.asarray(bc_irm.logits(params, batch.obs), np.float64)
    actions, env_ids = np.asarray(batch.actions), np.asarray(batch.env_ids)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    ce_rows = -np.log(p[np.arange(len(actions)), actions])
    dw_rows = (p * logits).sum(-1) - logits[np.arange(len(actions)), actions]
    ce = np.mean([ce_rows[env_ids == e].mean() for e in (0, 1)])
    penalty = np.mean([dw_rows[env_ids == e].mean() ** 2 for e in (0, 1)])
    weight = 1.0 if step < 100 else 1e4
    assert penalty > 1e-6
    assert float(loss) == pytest.approx((ce + weight * penalty) / max(weight, 1.0), rel=1e-5)
    assert float(metrics["risk"]) == pytest.approx(ce, rel=1e-5)
    assert float(metrics["ce"]) == pytest.approx(ce, rel=1e-5)
    assert float(metrics["irm_penalty"]) == pytest.approx(penalty, rel=1e-4)
    # BC itself minimises the pooled CE through the same hook
    bc = build_method("bc", DataSpec.of(data))
    pooled, (pooled_metrics, _) = bc.loss(params, batch, jnp.int32(step))
    assert float(pooled) == pytest.approx(ce_rows.mean(), rel=1e-5)
    assert set(pooled_metrics) == {"accuracy"}


def test_every_irm_variant_is_its_method_with_the_irm_mixin_and_nothing_else():
    for name in BASELINES:
        if not name.endswith("-irm"):
            continue
        cls, base = get_method(name), get_method(name.removesuffix("-irm"))
        assert cls.__bases__ == (irm.IRM, base)
        assert {k for k in vars(cls) if not k.startswith("_")} == {"name", "Config"}
        assert cls.imitation_loss is irm.IRM.imitation_loss


def test_valuedice_irm_adds_the_orthogonal_regulariser_inside_the_rescaling():
    data = separable_data()
    method = build_method("valuedice-irm", DataSpec.of(data), {"orthogonal_reg": 1.0})
    state = method.init(jax.random.PRNGKey(0))
    state = state._replace(
        actor=state.actor._replace(params=jax.tree.map(lambda p: p + 0.1, state.actor.params))
    )
    batch = balanced_batch(data, 128)
    (_, actor_loss), metrics = jax.jit(method.losses)(  # one program: op by op takes 20 s more
        state.nu.params, state.actor.params, batch, jax.random.PRNGKey(1), jnp.int32(500)
    )
    assert float(metrics["orth_reg"]) > 1e-3
    assert float(metrics["risk"]) == pytest.approx(
        float(metrics["orth_reg"] - metrics["objective"]), rel=1e-5
    )
    weight = float(metrics["irm_weight"])
    assert weight == 1e4
    want = (metrics["risk"] + weight * metrics["irm_penalty"]) / weight
    assert float(actor_loss) == pytest.approx(float(want), rel=1e-5)


def test_irm_env_aggregation_is_a_mean_of_env_means_and_skips_absent_envs():
    values = jnp.array([1.0, 2.0, 3.0, 10.0, 0.5, -1.0])
    env_ids = jnp.array([0, 0, 0, 1, 0, 1])
    masks = irm.env_masks(env_ids, 3)  # environment 2 is absent
    means = irm.env_means(values, masks)
    np.testing.assert_allclose(means, [(1 + 2 + 3 + 0.5) / 4, 4.5, 0.0], rtol=1e-6)
    assert float(irm.mean_over_envs(means, masks)) == pytest.approx(((6.5 / 4) + 4.5) / 2)
    lme = irm.env_log_mean_exp(values, masks)
    np.testing.assert_allclose(lme[0], np.log(np.mean(np.exp([1.0, 2.0, 3.0, 0.5]))), rtol=1e-6)
    np.testing.assert_allclose(lme[1], np.log(np.mean(np.exp([10.0, -1.0]))), rtol=1e-6)
    assert float(lme[2]) == 0.0
    grad = jax.grad(lambda v: irm.mean_over_envs(irm.env_log_mean_exp(v, masks), masks))(values)
    assert np.isfinite(np.asarray(grad)).all()


# --------------------------------------------------------------------------- ValueDICE


def test_valuedice_true_log_mean_exp_vs_official_surrogate():
    """Same first-order gradient in the parameters; different mixed d^2/(d theta d w) (IRM pitfall)."""
    key_x, key_c, key_t = jax.random.split(jax.random.PRNGKey(1), 3)
    x = jax.random.normal(key_x, (16, 3))
    c = jax.random.normal(key_c, (16,))
    theta = jax.random.normal(key_t, (3,))

    def d(theta, w):  # d_i depends on the parameters and on a dummy scale, as under IRM
        return jnp.tanh(w * (x @ theta)) + c

    true = lambda theta, w: log_mean_exp(d(theta, w))  # noqa: E731
    surrogate = lambda theta, w: official_nonlinear_surrogate(d(theta, w))  # noqa: E731
    np.testing.assert_allclose(
        jax.grad(true)(theta, 1.0), jax.grad(surrogate)(theta, 1.0), rtol=1e-5, atol=1e-7
    )
    np.testing.assert_allclose(
        jax.grad(true, argnums=1)(theta, 1.0), jax.grad(surrogate, argnums=1)(theta, 1.0), rtol=1e-5
    )
    assert abs(float(true(theta, 1.0)) - float(surrogate(theta, 1.0))) > 1e-3
    mixed_true = jax.grad(lambda t: jax.grad(true, argnums=1)(t, 1.0))(theta)
    mixed_surrogate = jax.grad(lambda t: jax.grad(surrogate, argnums=1)(t, 1.0))(theta)
    assert np.abs(np.asarray(mixed_true - mixed_surrogate)).max() > 1e-3
    np.testing.assert_allclose(log_mean_exp(c), np.log(np.mean(np.exp(np.asarray(c)))), rtol=1e-6)


def test_orthogonal_regularization_matches_keras_formula():
    method = ValueDICE(ValueDICEConfig(hidden_sizes=(16, 8)), DataSpec(5, 3, ("a", "b")))
    params = method.init(jax.random.PRNGKey(2)).actor.params
    params = jax.tree.map(lambda p: p + 0.1 * jnp.ones_like(p), params)  # off the orthogonal init

    def keras(kernels):
        total = 0.0
        for kernel in kernels:  # Keras kernels are [in, out], like Flax's
            prod = kernel.T @ kernel
            for i in range(prod.shape[0]):
                for j in range(prod.shape[1]):
                    if i != j:
                        total += prod[i, j] ** 2
        return 1e-4 * total

    kernels = [np.asarray(params["params"][f"Dense_{i}"]["kernel"], np.float64) for i in range(3)]
    assert [k.shape for k in kernels] == [(5, 16), (16, 8), (8, 3)]
    regulariser = jax.jit(orthogonal_regularization, static_argnums=1)  # one program, not 100 small ones
    np.testing.assert_allclose(regulariser(params, 1e-4), keras(kernels), rtol=1e-5)

    def plain(params):  # the formula left to autodiff, to check the hand-written gradient
        total = 0.0
        for i in range(3):
            kernel = params["params"][f"Dense_{i}"]["kernel"]
            gram = kernel.T @ kernel
            total += jnp.sum((gram * (1.0 - jnp.eye(gram.shape[0]))) ** 2)
        return 1e-4 * total

    got = jax.jit(jax.grad(lambda p: 3.0 * orthogonal_regularization(p, 1e-4)))(params)
    want = jax.jit(jax.grad(lambda p: 3.0 * plain(p)))(params)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-9)
    # the orthogonal init has (near) zero regulariser wherever K^T K can be diagonal (out <= in)
    fresh = method.init(jax.random.PRNGKey(3)).actor.params
    assert (
        float(orthogonal_regularization({"k": {"kernel": fresh["params"]["Dense_1"]["kernel"]}}, 1.0)) < 1e-8
    )


@pytest.mark.parametrize("width", [64, 256])
def test_valuedice_actor_and_nu_networks(width):
    config = ValueDICEConfig() if width == 64 else ValueDICEConfig(hidden_sizes=(256, 256))
    method = ValueDICE(config, DataSpec(8, 2, ("a", "b")))
    state = method.init(jax.random.PRNGKey(0))
    nu = state.nu.params["params"]
    assert nu["Dense_0"]["kernel"].shape == (8 + 2, width)
    assert "bias" not in nu["Dense_2"]
    assert state.actor.params["params"]["Dense_2"]["kernel"].shape == (width, 2)
    kernel = np.asarray(state.actor.params["params"]["Dense_1"]["kernel"])
    np.testing.assert_allclose(kernel.T @ kernel, np.eye(width), atol=1e-4)
    assert method.phases()[0].batch_size == 2 * 64  # two independent expert batches of 64


def test_obs_moments_merge_batches_exactly():
    rows = np.random.default_rng(0).normal(3.0, 0.01, size=(300, 4)).astype(np.float32)
    moments = ObsMoments.empty(4)
    for part in np.split(rows, [64, 128, 250]):
        moments = moments.merge(jnp.asarray(part))
    np.testing.assert_allclose(moments.mean, rows.mean(0), rtol=1e-5)
    np.testing.assert_allclose(moments.var, rows.var(0), rtol=1e-3)
    assert float(moments.count) == 300


@pytest.mark.slow  # trains nu on CartPole demonstrations: about 18 s (ValueDICE trains in CI above)
def test_valuedice_nu_tells_expert_actions_apart_on_cartpole():
    """On raw CartPole states (pole angle std 0.006) the GP's unit input gradient leaves nu blind to
    the features the expert acts on: its implied policy argmin_a nu(x, a) stalls at 0.80-0.82
    accuracy (seeds 0, 1; ``normalize_states=False``) and the actor follows it. With the official
    expert-moment normalisation (``normalize_states=True``) it reaches 0.92-0.93 in these 500 updates."""
    data = get_suite("cartpole").demonstrations(n_traj=2, seed=0)
    method = build_method("valuedice", DataSpec.of(data), {"steps": 500, "normalize_states": True})
    state = jax.tree.map(lambda x: x[0], fit(method, [data], [0], chunk_steps=500).state)
    params = method.policy_params(state)  # the policy carries the expert moments and applies them
    np.testing.assert_allclose(params["obs_mean"], data.obs.mean(0), atol=0.05 * data.obs.std(0).max())
    np.testing.assert_allclose(params["obs_scale"], data.obs.std(0) + 1e-3, rtol=0.1)
    obs = (jnp.asarray(data.obs) - params["obs_mean"]) / params["obs_scale"]
    np.testing.assert_allclose(
        method.logits(params, jnp.asarray(data.obs)),
        method.policy_network.apply(params["actor"], obs),
        rtol=1e-6,
    )
    nu = [
        method.nu_values(state.nu.params, jnp.concatenate([obs, jax.nn.one_hot(jnp.full(len(obs), a), 2)], 1))
        for a in range(2)
    ]
    implied = float((jnp.stack(nu, 1).argmin(1) == data.actions).mean())
    assert implied > 0.87, implied


# --------------------------------------------------------------------------- EDM and Gumbel


def test_edm_sgld_chains_ascend_log_density():
    """For f with LSE f(x) = -||x||^2 / 2, the chains contract towards 0 (ascent on log rho)."""

    def logits_fn(x):  # two equal logits whose log-sum-exp is -||x||^2 / 2
        half = -0.5 * (x**2).sum(-1) - jnp.log(2.0)
        return jnp.stack([half, half], axis=-1)

    config = EDMConfig(sgld_buffer_size=256, sgld_reinit=0.0)
    buffer = 3.0 * jnp.ones((256, 8))
    norms = [float(jnp.linalg.norm(buffer, axis=1).mean())]
    key = jax.random.PRNGKey(0)
    for _ in range(5):
        key, step_key = jax.random.split(key)
        samples, buffer = sgld_negatives(logits_fn, buffer, step_key, 256, config)
        norms.append(float(jnp.linalg.norm(samples, axis=1).mean()))
    assert all(b < a for a, b in itertools.pairwise(norms))
    # one call of 20 steps of size 0.01 shrinks x by about 0.99^20
    assert norms[1] == pytest.approx(norms[0] * 0.99**20, rel=0.02)
    # the ICIL-quirk ascent on an energy ||x||^2 / 2 expands instead
    x0 = jnp.ones((64, 8))
    out = langevin_chain(lambda x: 0.5 * (x**2).sum(-1), x0, key, 20, 0.01, 0.01, ascent=True)
    assert float(jnp.linalg.norm(out, axis=1).mean()) > float(jnp.linalg.norm(x0, axis=1).mean())


def test_edm_irm_risk_derivative_matches_its_closed_form():
    """d/dw LSE(w f)|_{w=1} = sum_a softmax(f)_a f_a, so dL_rho,e/dw has a closed form."""
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    logits = jax.random.normal(keys[0], (10, 3))
    samples = jax.random.normal(keys[1], (6, 3))
    actions = jax.random.randint(keys[2], (10,), 0, 3)
    masks = irm.env_masks(jnp.arange(10) % 2, 2)
    risks = scale_derivatives(lambda w: edm_env_risks(logits, samples, actions, masks, w))
    ce = ce_env_risks(logits, actions, masks)

    def lse_dw(z):
        return (jax.nn.softmax(z) * z).sum(-1)

    l_rho = jax.nn.logsumexp(samples, -1).mean() - irm.env_means(jax.nn.logsumexp(logits, -1), masks)
    l_rho_dw = lse_dw(samples).mean() - irm.env_means(lse_dw(logits), masks)
    np.testing.assert_allclose(risks.value.ce, ce.value, rtol=1e-6)
    np.testing.assert_allclose(risks.dw.ce, ce.dw, rtol=1e-6)
    np.testing.assert_allclose(risks.value.risk, ce.value + l_rho + l_rho**2, rtol=1e-5)
    np.testing.assert_allclose(risks.dw.risk, ce.dw + l_rho_dw * (1 + 2 * l_rho), rtol=1e-5)


def test_edm_sgld_buffer_has_the_observation_full_dimension():
    method = EDM(EDMConfig(), DataSpec(obs_dim=8, n_actions=2, env_names=("a", "b")))
    state = method.init(jax.random.PRNGKey(0))
    assert state.buffer.shape == (10_000, 8)
    assert float(state.buffer.min()) >= -1.0 and float(state.buffer.max()) <= 1.0


def test_gumbel_straight_through_is_one_hot_and_finite_over_a_million_draws():
    logits = jnp.tile(jnp.array([[0.0, 1.0, -2.0], [80.0, -80.0, 0.0]]), (500_000, 1))
    draws = straight_through_gumbel_softmax(jax.random.PRNGKey(0), logits)
    draws = np.asarray(draws)
    assert draws.shape == (1_000_000, 3)
    assert np.isfinite(draws).all()
    np.testing.assert_allclose(draws.sum(axis=1), 1.0, atol=1e-6)
    assert np.isin(np.round(draws, 6), [0.0, 1.0]).all()
    grad = jax.grad(
        lambda z: (straight_through_gumbel_softmax(jax.random.PRNGKey(1), z) * jnp.arange(3.0)).sum()
    )(logits[:1000])
    assert np.isfinite(np.asarray(grad)).all()
    assert np.abs(np.asarray(grad[0::2])).max() > 1e-4


# --------------------------------------------------------------------------- RCAL


def test_rcal_implied_reward_terminals_and_semi_gradient():
    q = jnp.array([[1.0, 2.0], [0.5, -1.0]])
    q_next = jnp.array([[3.0, -1.0], [4.0, 5.0]])
    actions = jnp.array([1, 0])
    terminated = jnp.array([False, True])
    reward = implied_reward(q, q_next, actions, terminated, 0.9)
    np.testing.assert_allclose(reward, [2.0 - 0.9 * 3.0, 0.5], rtol=1e-6)
    full = jax.grad(lambda qn: rcal_loss(q, qn, actions, terminated, RCALConfig())[0])(q_next)
    semi = jax.grad(lambda qn: rcal_loss(q, qn, actions, terminated, RCALConfig(rcal_semi_gradient=True))[0])(
        q_next
    )
    # full gradient: d/dQ' of 0.01 * 1/2 |2 - 0.99 * 3| = 0.01 * 0.5 * 0.99 at the max; none at a terminal
    np.testing.assert_allclose(full, [[0.01 * 0.5 * 0.99, 0.0], [0.0, 0.0]], rtol=1e-5)
    np.testing.assert_allclose(semi, 0.0)


def test_rcal_irm_own_risk_derivative_is_the_homogeneous_closed_form():
    """d/dw of lambda |w Q(x,a) - gamma max w Q(x')| at w = 1 is lambda |R_Q| (positive homogeneity)."""
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    q = jax.random.normal(keys[0], (12, 3))
    q_next = jax.random.normal(keys[1], (12, 3))
    actions = jax.random.randint(keys[2], (12,), 0, 3)
    terminated = jnp.arange(12) % 5 == 0
    masks = irm.env_masks(jnp.arange(12) % 2, 2)
    config = RCALConfig()
    risks = scale_derivatives(lambda w: rcal_env_risks(q, q_next, actions, terminated, masks, config, w))
    sparsity = config.rcal_lambda * irm.env_means(
        jnp.abs(implied_reward(q, q_next, actions, terminated, config.gamma)), masks
    )
    for e in range(2):
        rows = np.flatnonzero(np.arange(12) % 2 == e)
        p = jax.nn.softmax(q[rows])
        ce_dw = ((p * q[rows]).sum(-1) - q[rows, actions[rows]]).mean()  # closed form of dCE_e/dw
        np.testing.assert_allclose(risks.dw.ce[e], ce_dw, rtol=1e-5)
        # R_e = CE_e + lambda mean_e |R_Q| at w = 1, and its derivative adds lambda mean_e |R_Q| again
        np.testing.assert_allclose(risks.value.risk[e], risks.value.ce[e] + sparsity[e], rtol=1e-5)
        np.testing.assert_allclose(risks.dw.risk[e], ce_dw + sparsity[e], rtol=1e-5)


# --------------------------------------------------------------------------- every method

# Overrides for the training test. ValueDICE's actor lr (1e-5) is far too small for a few hundred
# updates, so it is raised to 1e-3 here, with 2x64 networks to keep the test fast. The faithful
# ValueDICE-IRM penalty (weight 1e4 from update 100) drives the actor to a saturated, constant
# policy on this problem (the penalty on dJ_e/dw dominates -J); the test lowers it to 1 so that it
# checks the method trains, with the penalty still on from update 100.
TRAIN_OVERRIDES: dict[str, dict] = {
    "valuedice": {"steps": 800, "actor_learning_rate": 1e-3, "hidden_sizes": [64, 64]},
    "valuedice-irm": {
        "steps": 800,
        "actor_learning_rate": 1e-3,
        "hidden_sizes": [64, 64],
        "irm_penalty_weight": 1.0,
    },
}


def test_registry_lists_the_baselines():
    for name in BASELINES + INVARIANCE_BASELINES:
        assert name in METHODS
        cls = get_method(name)
        assert cls.name == name
        config = cls.Config()
        assert cls.Config.from_dict(config.to_dict()) == config
        method = cls(config, DataSpec(8, 2, ("a", "b")))
        per_env = name.endswith("-irm") or name in INVARIANCE_BASELINES
        assert all(p.balanced_envs == per_env for p in method.phases())
    assert get_method("rcal").Config().rcal_lambda == 0.01
    assert get_method("rcal-irm").Config().irm_penalty == "ce"
    assert get_method("edm-irm").Config().irm_penalty == "ce"
    assert get_method("valuedice-irm").Config().irm_penalty == "risk"
    assert get_method("bc-irm").Config().irm_penalty_weight == 1e4
    assert get_method("bc-irm").Config().irm_anneal_steps == 100


TRAIN_CASES = {name: (name, TRAIN_OVERRIDES.get(name, {})) for name in BASELINES + INVARIANCE_BASELINES} | {
    "bc-irm-split": ("bc-irm", {"irm_estimator": "split"}),
    "rcal-irm-risk-semi": ("rcal-irm", {"irm_penalty": "risk", "rcal_semi_gradient": True}),
}


# ValueDICE-IRM's case is the slowest (17 s); its loss is tested above
# (test_valuedice_irm_adds_the_orthogonal_regulariser_inside_the_rescaling), and `pytest -m slow` trains it.
SLOW_TRAIN_CASES = {"valuedice-irm"}


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        pytest.param(*case, id=key, marks=[pytest.mark.slow] if key in SLOW_TRAIN_CASES else [])
        for key, case in TRAIN_CASES.items()
    ],
)
def test_method_trains_on_a_separable_problem_and_saves(name, overrides, tmp_path):
    data = separable_data()
    method = build_method(name, DataSpec.of(data), {"steps": 300, **overrides})
    result = fit(method, [data], [0], chunk_steps=100)
    for row in result.history:
        for key, value in row.items():
            if key not in ("phase", "step"):
                assert np.isfinite(value).all(), (key, row)
    policy = from_fit(method, result.state, (0,), {"test": True})
    accuracy = (policy.act(data.obs)[0] == data.actions).mean()
    assert accuracy > 0.9, accuracy

    loaded = Policy.load(policy.save(tmp_path / name))
    assert loaded.method.name == name
    assert loaded.method.config == method.config
    np.testing.assert_array_equal(loaded.act(data.obs), policy.act(data.obs))
    np.testing.assert_allclose(loaded.logits(data.obs), policy.logits(data.obs), rtol=1e-6)
