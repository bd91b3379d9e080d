"""ICIL: gradient routing of every loss term (Algorithm 2), per-environment modules, quirks, training."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from icil.data.transitions import Transitions
from icil.engine.checkpoint import TrainingCheckpoint
from icil.engine.training import fit
from icil.errors import IcilError
from icil.methods import METHODS, DataSpec, build_method, get_method
from icil.methods.icil import ICIL, ICILConfig, _compiled_init, apply_per_env
from icil.methods.method import Batch
from icil.policy.trained import Policy, from_fit

GROUPS = ("phi", "mu", "g_s", "g_eta", "psi", "c_s", "T", "pi")

# Algorithm 2: which parameter groups each term reaches (T's gradient from L_mi is an ascent).
PAPER_GROUPS = {
    "pi": {"phi", "pi"},
    "inv": {"phi"},
    "dyn": {"phi", "g_s", "psi", "mu", "g_eta"},
    "mi": {"phi", "mu", "T"},
    "energy": {"pi"},
    "env_classifier": {"c_s"},
}
# The official code: MI and energy give no gradient to the networks (MINE is still trained).
OFFICIAL_GROUPS = {**PAPER_GROUPS, "mi": {"T"}, "energy": set()}

FAST = {"steps": 200, "ebm_steps": 20, "ebm_chain_steps": 10, "ebm_buffer_size": 256}


def separable_data(n: int = 600, seed: int = 0) -> Transitions:
    """Two environments; the action is the sign of the first feature; a spurious copy scaled by env."""
    rng = np.random.default_rng(seed)
    env_ids = (np.arange(n) % 2).astype(np.int32)
    state = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
    actions = (state[:, 0] > 0).astype(np.int32)

    def observe(s):
        return np.concatenate([s, (1.0 + env_ids)[:, None] * s[:, :1], env_ids[:, None]], axis=1)

    next_state = state + 0.1 * (2 * actions[:, None] - 1)
    return Transitions(
        obs=observe(state).astype(np.float32),
        actions=actions,
        next_obs=observe(next_state).astype(np.float32),
        terminated=np.zeros(n, dtype=bool),
        env_ids=env_ids,
        episode_ids=np.zeros(n, dtype=np.int32),
        timesteps=np.arange(n, dtype=np.int32),
        env_names=("a", "b"),
        n_actions=2,
    )


@pytest.fixture(scope="module")
def data() -> Transitions:
    return separable_data()


def make(data: Transitions, **overrides) -> ICIL:
    return build_method("icil", DataSpec.of(data), {**FAST, **overrides})


def batch_of(data: Transitions, n: int = 64) -> Batch:
    index = np.arange(n)
    return Batch(
        obs=jnp.asarray(data.obs[index]),
        actions=jnp.asarray(data.actions[index]),
        next_obs=jnp.asarray(data.next_obs[index]),
        terminated=jnp.asarray(data.terminated[index]),
        env_ids=jnp.asarray(data.env_ids[index]),
    )


def term_gradients(method: ICIL, data: Transitions) -> tuple[dict, dict]:
    """Each term's gradient w.r.t. all networks, under the update's stop-gradient structure."""
    state = method.init(jax.random.PRNGKey(0))
    # A non-trivial energy model so that L_energy has a gradient.
    energy = jax.tree.map(lambda p: p + 0.3, state.energy.model.params)
    key = jax.random.PRNGKey(1)
    grads = gradient_program(method.config, method.spec)(state.nets.params, energy, batch_of(data), key)
    return grads, state.nets.params


@functools.lru_cache
def gradient_program(config: ICILConfig, spec: DataSpec):
    """One compiled program per config (and batch shape) for every test that asks for the terms'
    gradients: a single backward pass over all terms (jacrev of the dict of terms)."""
    method = ICIL(config, spec)

    @jax.jit
    def grads(nets, energy, batch, key):
        return jax.jacrev(lambda n: method.loss_terms(n, energy, batch, key)[0])(nets)

    return grads


def nonzero_groups(grad: dict) -> set[str]:
    return {g for g in GROUPS if any(np.abs(np.asarray(leaf)).sum() > 0 for leaf in jax.tree.leaves(grad[g]))}


# --------------------------------------------------------------------------- gradient routing


# the official mode compiles its own update (about 12 s each); its gradient routing runs with `-m slow`
@pytest.mark.parametrize(
    ("quirks", "expected"),
    [("paper", PAPER_GROUPS), pytest.param("official", OFFICIAL_GROUPS, marks=pytest.mark.slow)],
)
def test_each_term_reaches_exactly_its_algorithm_2_groups(data, quirks, expected) -> None:
    grads, _ = term_gradients(make(data, quirks=quirks), data)
    assert set(grads) == set(expected)
    for name, groups in expected.items():
        assert nonzero_groups(grads[name]) == groups, name
    # The batch holds both environments: each environment's modules get gradient from L_dyn.
    for group in ("mu", "g_eta"):
        per_env = [
            sum(float(np.abs(leaf[e]).sum()) for leaf in jax.tree.leaves(grads["dyn"][group])) for e in (0, 1)
        ]
        assert min(per_env) > 0, group


def test_mine_ascends_while_encoders_descend(data) -> None:
    """A descent step on L_mi's gradient raises the estimate through T and lowers it through phi, mu."""
    method = make(data)
    grads, nets = term_gradients(method, data)
    state = method.init(jax.random.PRNGKey(0))
    batch = batch_of(data)

    @jax.jit
    def mi(n):
        return method.loss_terms(n, state.energy.model.params, batch, jax.random.PRNGKey(1))[0]["mi"]

    def estimate(n):
        return float(mi(n))

    def stepped(groups, lr=1e-2):
        return {
            g: jax.tree.map(lambda p, d: p - lr * d, nets[g], grads["mi"][g]) if g in groups else nets[g]
            for g in nets
        }

    before = estimate(nets)
    assert estimate(stepped({"T"})) > before
    assert estimate(stepped({"phi", "mu"})) < before


# each switch compiles its own update (about 12 s); CI checks L_dyn's (the one whose removal also
# leaves L_energy passing through untrained networks), `-m slow` the other three
@pytest.mark.parametrize(
    ("switch", "term"),
    [
        pytest.param("use_inv", "inv", marks=pytest.mark.slow),
        ("use_dyn", "dyn"),
        pytest.param("use_mi", "mi", marks=pytest.mark.slow),
        pytest.param("use_energy", "energy", marks=pytest.mark.slow),
    ],
)
def test_ablation_switches_remove_a_terms_gradient(data, switch, term) -> None:
    grads, _ = term_gradients(make(data, **{switch: False}), data)
    expected = {"T"} if term == "mi" else set()
    assert nonzero_groups(grads[term]) == expected
    assert nonzero_groups(grads["pi"]) == {"phi", "pi"}


@pytest.mark.slow  # about 30 s; in CI each term's routing (above) and a whole fit (below) are checked
@pytest.mark.parametrize("quirks", ["paper", "official"])
def test_update_steps_every_group_with_the_sum_of_its_terms(data, quirks) -> None:
    """One Adam step on the summed term gradients; phi and pi take a second step in official mode."""
    method = make(data, quirks=quirks)
    state = method.init(jax.random.PRNGKey(0))
    batch = batch_of(data)
    key = jax.random.PRNGKey(3)

    new, metrics = jax.jit(method.update)(state, batch, key, jnp.int32(0))
    # the gradient of the summed terms: the sum of each term's (the routing tests' compiled program)
    per_term = gradient_program(method.config, method.spec)(
        state.nets.params, state.energy.model.params, batch, key
    )
    grads = jax.tree.map(lambda *terms: sum(terms), *per_term.values())
    single, _ = optax.adam(method.config.learning_rate).update(grads, optax.adam(1e-3).init(grads))
    steps = 2.0 if quirks == "official" else 1.0
    for group in GROUPS:
        factor = steps if group in ("phi", "pi") else 1.0
        for old, updated, step in zip(
            jax.tree.leaves(state.nets.params[group]),
            jax.tree.leaves(new.nets.params[group]),
            jax.tree.leaves(single[group]),
            strict=True,
        ):
            np.testing.assert_allclose(updated - old, factor * step, rtol=1e-4, atol=1e-7)
    # The energy model is frozen in the policy phase.
    for a, b in zip(jax.tree.leaves(state.energy), jax.tree.leaves(new.energy), strict=True):
        np.testing.assert_array_equal(a, b)
    assert {"loss_pi", "loss_inv", "loss_dyn", "loss_mi", "loss_energy", "accuracy"} <= set(metrics)


def test_a_missing_environment_gets_no_gradient(data) -> None:
    """Routing inside the loss: with only env-0 samples, env 1's mu and g_eta get zero gradient."""
    method = make(data)
    grads, _ = term_gradients(method, data.for_env(0))
    for group in ("mu", "g_eta"):
        leaves = jax.tree.leaves(grads["dyn"][group])
        assert all(np.abs(np.asarray(leaf[1])).sum() == 0 for leaf in leaves)
        assert sum(np.abs(np.asarray(leaf[0])).sum() for leaf in leaves) > 0


def test_energy_phase_trains_only_the_energy_model(data) -> None:
    method = make(data)
    state = method.init(jax.random.PRNGKey(0))
    phase = method.phases()[0]
    assert [p.name for p in method.phases()] == ["energy", "policy"]
    assert phase.steps == FAST["ebm_steps"] and phase.batch_size == method.config.ebm_batch_size
    new, metrics = jax.jit(phase.update)(state, batch_of(data), jax.random.PRNGKey(1), jnp.int32(0))
    for a, b in zip(jax.tree.leaves(state.nets), jax.tree.leaves(new.nets), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not all(
        np.array_equal(a, b)
        for a, b in zip(
            jax.tree.leaves(state.energy.model.params), jax.tree.leaves(new.energy.model.params), strict=True
        )
    )
    assert {"ebm_loss_cd", "ebm_loss_rg"} <= set(metrics)


def test_quirks_set_the_langevin_sign_and_the_energy_models_clip() -> None:
    spec = DataSpec(obs_dim=4, n_actions=2, env_names=("a", "b"))
    paper, official = ICIL(ICILConfig(), spec), ICIL(ICILConfig(quirks="official"), spec)
    assert not paper.pcd.ascent and official.pcd.ascent
    params = {"kernel": jnp.zeros((2, 3)), "bias": jnp.zeros(4)}
    grads = {"kernel": jnp.full((2, 3), 4.0), "bias": jnp.full(4, 1.0)}  # global norm 10
    for method, seen in ((paper, 1.0), (official, 0.1 / (10.0 + 1e-6))):
        optimizer = method.ebm_optimizer
        _, state = optimizer.update(grads, optimizer.init(params), params)
        # Adam's first moment after one step: (1 - b1) times the gradient it was given
        (mu,) = optax.tree_utils.tree_get_all_with_path(state, "mu")
        for leaf, grad in zip(jax.tree.leaves(mu[1]), jax.tree.leaves(grads), strict=True):
            np.testing.assert_allclose(leaf, 0.1 * seen * grad, rtol=1e-6)


# --------------------------------------------------------------------------- per-environment modules


def test_samples_are_routed_to_their_own_environment(data) -> None:
    method = make(data)
    nets = method.init_nets(jax.random.PRNGKey(0))
    batch = batch_of(data)
    env_ids = np.asarray(batch.env_ids)
    before = apply_per_env(method.mu, nets["mu"], batch.obs, batch.env_ids)
    perturbed = jax.tree.map(lambda p: p.at[1].add(0.5), nets["mu"])
    after = apply_per_env(method.mu, perturbed, batch.obs, batch.env_ids)
    changed = np.abs(np.asarray(after - before)).max(axis=1) > 0
    np.testing.assert_array_equal(changed, env_ids == 1)
    # Each row equals its own environment's network applied alone.
    for e in (0, 1):
        own = method.mu.apply(jax.tree.map(lambda p, e=e: p[e], nets["mu"]), batch.obs)
        np.testing.assert_allclose(np.asarray(before)[env_ids == e], np.asarray(own)[env_ids == e], rtol=1e-5)


def test_per_environment_parameters_are_stacked(data) -> None:
    method = make(data)
    nets = method.init_nets(jax.random.PRNGKey(0))
    for group in ("mu", "g_eta"):
        leaves = jax.tree.leaves(nets[group])
        assert all(leaf.shape[0] == 2 for leaf in leaves)
        kernels = [leaf for leaf in leaves if leaf.ndim == 3]
        assert all(not np.array_equal(k[0], k[1]) for k in kernels)  # independent initialisations


def test_initialisation_matches_flax_dense_defaults(data) -> None:
    """One-draw init: Flax's tree structure, LeCun-normal kernels (std 1/sqrt(fan_in)), zero biases."""
    method = make(data, hidden_sizes=(256, 256))
    nets = method.init_nets(jax.random.PRNGKey(0))
    flax_phi = method.phi.init(jax.random.PRNGKey(1), jnp.zeros((1, data.obs_dim)))
    assert jax.tree.structure(nets["phi"]) == jax.tree.structure(flax_phi)
    ours = jax.tree_util.tree_flatten_with_path(nets["phi"])[0]
    theirs = jax.tree.leaves(flax_phi)
    for (path, leaf), reference in zip(ours, theirs, strict=True):
        assert leaf.shape == reference.shape
        if path[-1].key == "bias":
            assert not np.any(np.asarray(leaf)) and not np.any(np.asarray(reference))
        else:
            expected = 1 / np.sqrt(leaf.shape[0])
            assert np.std(np.asarray(leaf)) == pytest.approx(expected, rel=0.1)
            assert np.std(np.asarray(reference)) == pytest.approx(expected, rel=0.1)
            assert np.abs(np.asarray(leaf)).max() <= 2 * expected / 0.8796 + 1e-6
    # Every kernel is distinct (no two networks share a slice of the draw).
    kernels = [
        np.asarray(k).ravel()[:16]
        for path, k in jax.tree_util.tree_flatten_with_path(nets)[0]
        if path[-1].key == "kernel"
    ]
    assert len({k.tobytes() for k in kernels}) == len(kernels)


# --------------------------------------------------------------------------- config


def test_config_validation_and_registry() -> None:
    assert METHODS["icil"] == "icil.methods.icil:ICIL" and get_method("icil") is ICIL
    with pytest.raises(IcilError, match="quirks"):
        ICILConfig(quirks="pytorch")
    with pytest.raises(IcilError, match="rep_size"):
        ICILConfig(rep_size=0)
    with pytest.raises(IcilError, match="unknown config field"):
        ICILConfig.from_dict({"lambda_mi": 1.0})
    config = ICILConfig.from_dict({"quirks": "official", "use_mi": "false", "rep_size": "32"})
    assert config.official and not config.use_mi and config.rep_size == 32
    defaults = ICILConfig()
    assert (defaults.batch_size, defaults.steps, defaults.rep_size) == (64, 10_000, 16)
    assert (defaults.ebm_steps, defaults.ebm_chain_steps, defaults.ebm_batch_size) == (1000, 100, 64)
    assert (defaults.ebm_step_size, defaults.ebm_noise, defaults.ebm_buffer_size) == (0.01, 0.01, 10_000)


# --------------------------------------------------------------------------- training


@pytest.fixture(scope="module")
def trained(data):
    method = make(data)
    return method, fit(method, [data], seeds=[0, 1], chunk_steps=100)


def test_icil_fits_a_separable_problem(trained) -> None:
    _, result = trained
    last = result.history[-1]
    assert last["phase"] == "policy" and last["step"] == FAST["steps"]
    assert min(last["accuracy"]) > 0.95
    assert [h["phase"] for h in result.history] == ["energy", "policy", "policy"]
    for key in ("loss_pi", "loss_inv", "loss_dyn", "loss_mi", "loss_energy", "loss_env_classifier"):
        assert np.isfinite(last[key]).all()


def test_a_seed_gives_identical_parameters_twice_even_stopped_and_resumed(data, trained, tmp_path) -> None:
    """The second fit is stopped after its first policy chunk and resumed from its checkpoint,
    past the end of the energy phase (``tests/test_checkpoint.py`` has the rest of checkpointing)."""
    method, first = trained

    def stop(phase: str, done: int, total: int, metrics: dict) -> None:
        if phase == "policy":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(method, [data], [0, 1], 100, on_chunk=stop, checkpoint=TrainingCheckpoint(tmp_path, 0.0))
    seen = []
    second = fit(
        method,
        [data],
        seeds=[0, 1],
        chunk_steps=100,
        on_chunk=lambda phase, done, total, metrics: seen.append((phase, done)),
        checkpoint=TrainingCheckpoint(tmp_path),
    )
    assert seen == [("policy", 200)]  # the energy phase and the first policy chunk were read back
    for a, b in zip(jax.tree.leaves(first.state), jax.tree.leaves(second.state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert second.history == first.history and set(second.seconds) == {"energy", "policy"}
    # Different seeds give different runs.
    assert not np.array_equal(
        np.asarray(jax.tree.leaves(first.state.nets.params["phi"])[0][0]),
        np.asarray(jax.tree.leaves(first.state.nets.params["phi"])[0][1]),
    )


def test_policy_acts_through_phi_and_pi_and_round_trips(trained, data, tmp_path) -> None:
    method, result = trained
    policy = from_fit(method, result.state, (0, 1), {"note": "test"})
    assert set(policy.params) == {"phi", "pi"}
    obs = data.obs[:50]
    expected = jax.vmap(lambda phi, pi: method.pi.apply(pi, method.phi.apply(phi, jnp.asarray(obs))))(
        result.state.nets.params["phi"], result.state.nets.params["pi"]
    )
    np.testing.assert_allclose(policy.logits(obs), np.asarray(expected), rtol=1e-5, atol=1e-6)
    assert (policy.act(obs)[0] == data.actions[:50]).mean() > 0.9
    loaded = Policy.load(policy.save(tmp_path / "icil-policy"))
    assert loaded.method.config == method.config and loaded.seeds == (0, 1)
    np.testing.assert_array_equal(loaded.act(obs), policy.act(obs))


def test_compiled_init_programs_are_shared_and_bounded(data) -> None:
    spec = DataSpec.of(data)
    assert _compiled_init(ICIL, ICILConfig(), spec) is _compiled_init(ICIL, ICILConfig(), spec)
    for rep_size in range(1, 41):  # wrapping in jit compiles nothing until called
        _compiled_init(ICIL, ICILConfig(rep_size=rep_size), spec)
    assert _compiled_init.cache_info().currsize == _compiled_init.cache_info().maxsize == 32


def test_standardized_dynamics_loss_weighs_each_dimension_by_its_batch_variance() -> None:
    from icil.methods.icil import MIN_DYN_VARIANCE, dynamics_loss

    rng = np.random.default_rng(0)
    next_obs = rng.normal(size=(64, 3)) * np.array([1.0, 10.0, 1e-4])  # a wide and a near-constant column
    predicted = next_obs + rng.normal(size=(64, 3))
    raw = float(dynamics_loss(jnp.asarray(next_obs), jnp.asarray(predicted)))
    standardized = float(dynamics_loss(jnp.asarray(next_obs), jnp.asarray(predicted), standardized=True))
    variance = np.maximum(next_obs.var(axis=0), MIN_DYN_VARIANCE)
    squared = (next_obs - predicted) ** 2
    assert raw == pytest.approx(squared.sum(axis=1).mean(), rel=1e-5)
    assert standardized == pytest.approx((squared / variance).sum(axis=1).mean(), rel=1e-5)
    # the variance is a constant of the loss: the gradient is the raw one, rescaled per dimension
    grad = jax.grad(lambda p: dynamics_loss(jnp.asarray(next_obs), p, standardized=True))(
        jnp.asarray(predicted)
    )
    np.testing.assert_allclose(grad, 2 * (predicted - next_obs) / variance / len(next_obs), rtol=1e-4)
    with pytest.raises(IcilError, match="dyn_scale"):
        ICILConfig(dyn_scale="whitened")
