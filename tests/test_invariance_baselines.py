"""DomainBed's invariance baselines on BC (issue 42): V-REx, GroupDRO and CORAL.

Each objective against numpy by hand on a tiny batch, GroupDRO's weights and CORAL's penalty on
their own, and each method trained, saved, loaded, evaluated and exported on real CartPole data."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icil.engine.training import fit
from icil.errors import IcilError
from icil.evaluation.control import evaluate_policy
from icil.methods import METHODS, build_method, get_method, irm
from icil.methods.bc import BC
from icil.methods.coral import CORAL, coral_penalty, env_feature_moments
from icil.methods.groupdro import GroupDRO, groupdro_weights, uniform_weights
from icil.methods.method import Batch, DataSpec
from icil.methods.train_state import ImitationRisk
from icil.methods.vrex import VREx
from icil.policy.predict import export_policy, load_exported
from icil.policy.trained import Policy, from_fit
from test_baselines import separable_data

MIXINS = {"bc-vrex": VREx, "bc-groupdro": GroupDRO, "bc-coral": CORAL}
SPEC = DataSpec(obs_dim=3, n_actions=3, env_names=("a", "b", "c"))
SMALL = {"hidden_sizes": [5, 4]}


def tiny_batch(env_ids=(0, 0, 0, 1, 1, 2, 2, 2, 2), seed: int = 0) -> Batch:
    """A few rows of 3-dimensional observations, 3 actions, environments of uneven sizes."""
    rng = np.random.default_rng(seed)
    n = len(env_ids)
    obs = jnp.asarray(rng.normal(size=(n, 3)), jnp.float32)
    return Batch(
        obs=obs,
        actions=jnp.asarray(rng.integers(0, 3, n), jnp.int32),
        next_obs=obs,
        terminated=jnp.zeros(n, bool),
        env_ids=jnp.asarray(env_ids, jnp.int32),
    )


def elu(x: np.ndarray) -> np.ndarray:
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0)))


def forward_by_hand(params, obs) -> tuple[np.ndarray, np.ndarray]:
    """The 2-hidden-layer ELU MLP in float64: (penultimate features, logits)."""
    layers = {k: {n: np.asarray(v, np.float64) for n, v in p.items()} for k, p in params["params"].items()}
    h = np.asarray(obs, np.float64)
    for name in ("Dense_0", "Dense_1"):
        h = elu(h @ layers[name]["kernel"] + layers[name]["bias"])
    return h, h @ layers["Dense_2"]["kernel"] + layers["Dense_2"]["bias"]


def ce_by_env(params, batch: Batch, n_envs: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """CE_e per environment (nan where absent) and each environment's presence, in float64."""
    _, logits = forward_by_hand(params, batch.obs)
    z = logits - logits.max(-1, keepdims=True)
    log_p = z - np.log(np.exp(z).sum(-1, keepdims=True))
    actions, env_ids = np.asarray(batch.actions), np.asarray(batch.env_ids)
    ce_rows = -log_p[np.arange(len(actions)), actions]
    present = np.array([(env_ids == e).any() for e in range(n_envs)])
    ce = np.array([ce_rows[env_ids == e].mean() if present[e] else np.nan for e in range(n_envs)])
    return ce, present


def coral_by_hand(features: np.ndarray, env_ids: np.ndarray, n_envs: int) -> float:
    """DomainBed's CORAL penalty, its loop over environment pairs written out."""
    envs = [features[env_ids == e] for e in range(n_envs) if (env_ids == e).any()]
    total, pairs = 0.0, 0
    for i in range(len(envs)):
        for j in range(i + 1, len(envs)):
            x, y = envs[i], envs[j]
            mean_diff = ((x.mean(0) - y.mean(0)) ** 2).mean()
            cova_diff = ((np.cov(x, rowvar=False, ddof=1) - np.cov(y, rowvar=False, ddof=1)) ** 2).mean()
            total, pairs = total + mean_diff + cova_diff, pairs + 1
    return total / max(pairs, 1)


def init_params(method, seed: int = 0):
    return method.init(jax.random.PRNGKey(seed)).params


# --------------------------------------------------------------------------- the methods


def test_each_method_is_bc_with_its_mixin_and_nothing_else():
    for name, mixin in MIXINS.items():
        assert name in METHODS
        cls = get_method(name)
        assert cls.__bases__ == (mixin, BC) and cls.name == name and cls.runs_on_frames
        assert {k for k in vars(cls) if not k.startswith("_")} == {"name", "Config"}
        # the one hook, shared; each objective says only its env_objective
        assert cls.imitation_loss is irm.EnvRiskObjective.imitation_loss
        assert cls.env_objective is mixin.env_objective and "env_objective" in vars(mixin)
        assert issubclass(mixin, irm.BalancedEnvs) and not issubclass(mixin, irm.IRM)
        method = cls(cls.Config(), SPEC)
        assert all(phase.balanced_envs for phase in method.phases())


def test_defaults_are_domainbeds_and_configs_are_validated():
    assert get_method("bc-vrex").Config().vrex_penalty_weight == 10.0  # vrex_lambda
    assert get_method("bc-vrex").Config().vrex_anneal_steps == 500  # vrex_penalty_anneal_iters
    assert get_method("bc-groupdro").Config().groupdro_eta == 1e-2
    assert get_method("bc-coral").Config().coral_gamma == 1.0  # mmd_gamma
    bad = {
        "bc-vrex": [
            {"vrex_penalty_weight": -1.0},
            {"vrex_penalty_weight": float("inf")},
            {"vrex_anneal_steps": -1},
        ],
        "bc-groupdro": [{"groupdro_eta": -0.1}, {"groupdro_eta": float("nan")}],
        "bc-coral": [{"coral_gamma": -1.0}],
    }
    for name, cases in bad.items():
        for overrides in cases:
            field = next(iter(overrides))
            with pytest.raises(IcilError, match=field):
                get_method(name).Config.from_dict(overrides)


# --------------------------------------------------------------------------- V-REx


@pytest.mark.parametrize(("step", "weight"), [(5, 1.0), (499, 1.0), (500, 10.0), (3000, 10.0)])
def test_vrex_loss_is_mean_risk_plus_beta_variance_worked_by_hand(step, weight):
    method = build_method("bc-vrex", SPEC, SMALL)
    params = init_params(method)
    batch = tiny_batch()
    loss, (metrics, carry) = jax.jit(method.loss)(params, batch, jnp.int32(step))
    ce, _ = ce_by_env(params, batch)
    variance = ((ce - ce.mean()) ** 2).mean()  # DomainBed's population variance
    assert variance > 1e-6 and carry is None
    assert float(loss) == pytest.approx(ce.mean() + weight * variance, rel=1e-5)  # not rescaled
    assert float(metrics["vrex_penalty"]) == pytest.approx(variance, rel=1e-4)
    assert float(metrics["vrex_weight"]) == weight
    assert float(metrics["risk"]) == pytest.approx(ce.mean(), rel=1e-5)
    assert float(metrics["ce"]) == pytest.approx(ce.mean(), rel=1e-5)


def test_vrex_skips_an_absent_environment():
    method = build_method("bc-vrex", SPEC, SMALL)
    params = init_params(method)
    batch = tiny_batch(env_ids=(0, 1, 1, 0, 1, 0))  # environment 2 is absent
    loss, (metrics, _) = jax.jit(method.loss)(params, batch, jnp.int32(700))
    ce, present = ce_by_env(params, batch)
    ce = ce[present]
    assert float(loss) == pytest.approx(ce.mean() + 10.0 * ((ce - ce.mean()) ** 2).mean(), rel=1e-5)
    assert float(metrics["risk"]) == pytest.approx(ce.mean(), rel=1e-5)


# --------------------------------------------------------------------------- GroupDRO


def test_groupdro_loss_and_weights_worked_by_hand():
    eta = 0.5
    method = build_method("bc-groupdro", SPEC, {**SMALL, "groupdro_eta": eta})
    params = init_params(method)
    assert np.array_equal(method.init(jax.random.PRNGKey(0)).carry, np.full(3, 1 / 3, np.float32))
    batch = tiny_batch()
    q = jnp.array([0.2, 0.5, 0.3], jnp.float32)
    loss, (metrics, new_q) = jax.jit(method.loss)(params, batch, jnp.int32(0), q)
    ce, _ = ce_by_env(params, batch)
    want = np.asarray(q, np.float64) * np.exp(eta * ce)
    want /= want.sum()
    np.testing.assert_allclose(new_q, want, rtol=1e-5)
    assert float(loss) == pytest.approx(want @ ce, rel=1e-5)  # the loss uses the updated weights
    for e in range(3):
        assert float(metrics[f"groupdro_weight_{e}"]) == pytest.approx(want[e], rel=1e-5)
    assert float(metrics["risk"]) == pytest.approx(ce.mean(), rel=1e-5)

    # the weights are detached: the gradient is that of sum_e q'_e CE_e with q' held fixed
    masks = irm.env_masks(batch.env_ids, 3)
    fixed = jnp.asarray(new_q)

    def weighted(p):
        return fixed @ irm.env_cross_entropy(method.logits(p, batch.obs), batch.actions, masks)

    got = jax.jit(jax.grad(lambda p: method.loss(p, batch, jnp.int32(0), q)[0]))(params)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(jax.jit(jax.grad(weighted))(params)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_groupdro_keeps_an_absent_environments_weight():
    method = build_method("bc-groupdro", SPEC, {**SMALL, "groupdro_eta": 0.5})
    params = init_params(method)
    batch = tiny_batch(env_ids=(0, 1, 1, 0, 1, 0))  # environment 2 is absent
    q = jnp.array([0.2, 0.5, 0.3], jnp.float32)
    loss, (_, new_q) = jax.jit(method.loss)(params, batch, jnp.int32(0), q)
    ce, _ = ce_by_env(params, batch)
    assert float(new_q[2]) == float(q[2])  # exactly
    present = np.array([0.2, 0.5]) * np.exp(0.5 * ce[:2])
    present *= 0.7 / present.sum()
    np.testing.assert_allclose(new_q[:2], present, rtol=1e-5)
    assert float(loss) == pytest.approx(present @ ce[:2] / 0.7, rel=1e-5)


def test_groupdro_weights_move_towards_the_worst_environment():
    masks = jnp.ones((3, 4))
    risks = jnp.array([1.0, 2.0, 0.5])
    weights = [uniform_weights(3)]
    for _ in range(50):
        weights.append(groupdro_weights(weights[-1], risks, masks, 0.1))
    q = np.asarray(weights)
    assert (np.diff(q[:, 1]) > 0).all() and (np.diff(q[:, 2]) < 0).all()
    np.testing.assert_allclose(q.sum(axis=1), 1.0, rtol=1e-6)
    # after t steps q_e is proportional to exp(eta t R_e): no drift from the running normalisation
    want = np.exp(0.1 * 50 * np.asarray(risks, np.float64))
    np.testing.assert_allclose(q[-1], want / want.sum(), rtol=1e-4)
    # huge risks do not overflow (the exponent is shifted by its maximum)
    assert np.isfinite(np.asarray(groupdro_weights(uniform_weights(3), 1e4 * risks, masks, 1.0))).all()


def test_groupdro_training_upweights_the_environment_it_fits_worst():
    """Environment 1's actions are coin flips: its risk stays near log 2, and its weight grows."""
    data = separable_data(n=512)
    noisy = data.env_ids == 1
    actions = data.actions.copy()
    actions[noisy] = np.random.default_rng(0).integers(0, 2, noisy.sum())
    data = dataclasses.replace(data, actions=actions)
    method = build_method("bc-groupdro", DataSpec.of(data), {"steps": 300})
    result = fit(method, [data], [0], chunk_steps=100)
    q = np.asarray(result.state.carry[0])
    assert q[1] > 0.75 and q.sum() == pytest.approx(1.0, rel=1e-5)
    history = [row["groupdro_weight_1"][0] for row in result.history]
    assert history == sorted(history)


def test_groupdro_needs_its_carried_weights():
    method = build_method("bc-groupdro", SPEC, SMALL)
    risk = ImitationRisk(lambda: None, lambda masks, w: None)
    with pytest.raises(IcilError, match="environment weights"):
        method.env_objective(jnp.ones(3), jnp.ones((3, 4)), risk, jnp.int32(0), None)


# --------------------------------------------------------------------------- CORAL


def test_coral_penalty_matches_domainbed_by_hand():
    rng = np.random.default_rng(1)
    features = rng.normal(size=(12, 4))
    env_ids = np.array([0, 1, 2, 0, 1, 2, 2, 1, 2, 0, 2, 1])
    masks = irm.env_masks(jnp.asarray(env_ids), 3)
    got = jax.jit(coral_penalty)(jnp.asarray(features, jnp.float32), masks)
    assert float(got) == pytest.approx(coral_by_hand(features, env_ids, 3), rel=1e-5)
    means, covariances = env_feature_moments(jnp.asarray(features, jnp.float32), masks)
    for e in range(3):
        rows = features[env_ids == e]
        np.testing.assert_allclose(means[e], rows.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(covariances[e], np.cov(rows, rowvar=False, ddof=1), rtol=1e-4, atol=1e-6)
    # an absent environment leaves its pairs out
    two = irm.env_masks(jnp.asarray(np.where(env_ids == 2, 0, env_ids)), 3)
    expected = coral_by_hand(features, np.where(env_ids == 2, 0, env_ids), 3)
    assert float(coral_penalty(jnp.asarray(features, jnp.float32), two)) == pytest.approx(expected, rel=1e-5)
    one = irm.env_masks(jnp.zeros(12, jnp.int32), 3)
    assert float(coral_penalty(jnp.asarray(features, jnp.float32), one)) == 0.0


def test_coral_penalty_is_zero_for_identically_distributed_features_and_positive_otherwise():
    rng = np.random.default_rng(2)
    rows = rng.normal(size=(6, 5)).astype(np.float32)
    same = np.concatenate([rows, rows[::-1], rows[[2, 0, 4, 1, 5, 3]]])  # the same rows, reordered
    env_ids = jnp.repeat(jnp.arange(3), 6)
    masks = irm.env_masks(env_ids, 3)
    assert float(coral_penalty(jnp.asarray(same), masks)) == pytest.approx(0.0, abs=1e-10)
    shifted = same.copy()
    shifted[6:12] += 0.5  # environment 1's mean moves: mean_diff > 0
    scaled = same.copy()
    scaled[12:] = rows.mean(0) + 2.0 * (rows - rows.mean(0))  # same mean, 4x the covariance
    for features in (shifted, scaled):
        assert float(coral_penalty(jnp.asarray(features), masks)) > 1e-3
    assert float(coral_by_hand(shifted, np.asarray(env_ids), 3)) == pytest.approx(
        float(coral_penalty(jnp.asarray(shifted), masks)), rel=1e-5
    )


@pytest.mark.parametrize("gamma", [1.0, 3.0])
def test_coral_loss_on_the_policy_networks_penultimate_features_worked_by_hand(gamma):
    method = build_method("bc-coral", SPEC, {**SMALL, "coral_gamma": gamma})
    params = init_params(method)
    batch = tiny_batch()
    features, logits = forward_by_hand(params, batch.obs)
    np.testing.assert_allclose(method.features(params, batch.obs), features, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(method.logits(params, batch.obs), logits, rtol=1e-5, atol=1e-6)
    loss, (metrics, carry) = jax.jit(method.loss)(params, batch, jnp.int32(0))
    ce, _ = ce_by_env(params, batch)
    penalty = coral_by_hand(features, np.asarray(batch.env_ids), 3)
    assert penalty > 1e-6 and carry is None
    assert float(metrics["coral_penalty"]) == pytest.approx(penalty, rel=1e-4)
    assert float(loss) == pytest.approx(ce.mean() + gamma * penalty, rel=1e-5)
    assert float(metrics["risk"]) == pytest.approx(ce.mean(), rel=1e-5)


def test_coral_needs_the_features():
    method = build_method("bc-coral", SPEC, SMALL)
    risk = ImitationRisk(lambda: None, lambda masks, w: None)  # no features
    with pytest.raises(IcilError, match="features"):
        method.env_objective(jnp.ones(3), jnp.ones((3, 4)), risk, jnp.int32(0), None)


# --------------------------------------------------------------------------- on CartPole


@pytest.mark.parametrize("name", list(MIXINS))
def test_method_trains_saves_loads_evaluates_and_exports_on_cartpole(
    name, cartpole_suite, cartpole_data, tmp_path
):
    method = build_method(name, DataSpec.of(cartpole_data), {"steps": 40})
    result = fit(method, [cartpole_data], [0, 1], chunk_steps=20)
    for row in result.history:
        for key, value in row.items():
            if key not in ("phase", "step"):
                assert np.isfinite(value).all(), (key, row)
    assert result.history[-1]["accuracy"][0] > result.history[0]["accuracy"][0] - 0.05
    if name == "bc-groupdro":  # the weights are each run's own state, trained along
        weights = np.asarray(result.state.carry)
        assert weights.shape == (2, 2) and not np.allclose(weights, 0.5)
        np.testing.assert_allclose(weights.sum(axis=1), 1.0, rtol=1e-5)
    policy = from_fit(method, result.state, (0, 1), {"suite": cartpole_suite.to_json()})
    loaded = Policy.load(policy.save(tmp_path / name))
    assert loaded.method.name == name and loaded.method.config == method.config
    obs = cartpole_data.obs[:200]
    np.testing.assert_array_equal(loaded.act(obs), policy.act(obs))
    rows = evaluate_policy(loaded, cartpole_suite, envs=("train0",), episodes=2)
    assert len(rows) == 2 and rows["normalized_return"].notna().all()
    call = load_exported(export_policy(loaded, tmp_path / f"{name}.jaxexport", run=1, platforms=["cpu"]))
    np.testing.assert_allclose(call(obs), loaded.predict(obs, run=1), atol=1e-6)


@pytest.mark.slow  # 3 methods x 10k updates on 20 trajectories per environment, then 20 games each
def test_the_methods_fit_their_training_data_on_cartpole(cartpole_suite):
    data = cartpole_suite.demonstrations(n_traj=20, seed=0)
    scores = {}
    for name in MIXINS:
        method = build_method(name, DataSpec.of(data), {"steps": 10_000})
        result = fit(method, [data], [0, 1], chunk_steps=2500)
        policy = from_fit(method, result.state, (0, 1), {"suite": cartpole_suite.to_json()})
        rows = evaluate_policy(policy, cartpole_suite, envs=("train0",), episodes=20)
        scores[name] = rows["normalized_return"].tolist()
    print(scores)
    for name, values in scores.items():
        assert min(values) >= 0.9, (name, scores)


def test_coral_on_frames_aligns_the_cnns_dense_features():
    """On frame stacks the penultimate features are FrameCNN's dense ReLU layer (64 wide)."""
    spec = DataSpec(obs_dim=4 * 84 * 84, n_actions=9, env_names=("a", "b"), obs_shape=(4, 84, 84))
    method = build_method("bc-coral", spec, {"batch_size": 8})
    state = method.init(jax.random.PRNGKey(0))
    obs = jnp.asarray(np.random.default_rng(0).integers(0, 256, (8, 4, 84, 84)), jnp.uint8)
    batch = Batch(obs, jnp.arange(8) % 9, obs, jnp.zeros(8, bool), jnp.arange(8) % 2)
    features = method.features(state.params, obs)
    assert features.shape == (8, 64) and float(features.min()) >= 0.0
    _, metrics = jax.jit(method.update)(state, batch, jax.random.PRNGKey(1), jnp.int32(0))
    masks = irm.env_masks(batch.env_ids, 2)
    assert float(metrics["coral_penalty"]) == pytest.approx(float(coral_penalty(features, masks)), rel=1e-4)
    assert np.isfinite(float(metrics["loss"]))
