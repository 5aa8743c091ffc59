"""Networks: S5/LSTM reset semantics against a step-by-step reference, shapes, checkpoints."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.networks.heads import (
    Gaussian,
    box_log_prob,
    box_sample,
    gaussian_kl,
)
from agents.networks.model import (
    BeliefAgentNet,
    NetworkConfig,
    init_params,
    initial_carry,
    memories,
    params_from_bytes,
    params_to_bytes,
)
from agents.networks.sequence import LSTM, S5

T = 11
RESET_PATTERNS = [
    jnp.zeros(T, bool).at[4].set(True).at[5].set(True).at[9].set(True),
    jnp.zeros(T, bool).at[0].set(True).at[7].set(True),
]


def _sequence_models():
    return [S5(features=8, state_size=4, num_layers=2), LSTM(features=8)]


def _perturbed(carry, key):
    leaves, tree = jax.tree.flatten(carry)
    keys = jax.random.split(key, len(leaves))
    noise = [
        jax.random.normal(k, x.shape).astype(x.dtype) for k, x in zip(keys, leaves, strict=True)
    ]
    return jax.tree.unflatten(tree, [x + n for x, n in zip(leaves, noise, strict=True)])


@pytest.mark.parametrize("model", _sequence_models(), ids=["s5", "lstm"])
def test_scan_with_resets_matches_step_by_step_reference(model):
    """The parallel scan with reset flags equals running one step at a time and replacing
    the carry by the initial carry by hand at every task start; after a reset nothing
    before it (inputs or carry) matters."""
    xs = jax.random.normal(jax.random.key(1), (T, 5))
    params = jax.jit(model.init)(jax.random.key(0), model.initial_carry(), xs, RESET_PATTERNS[0])
    scan = jax.jit(model.apply)
    step = jax.jit(lambda c, x: model.apply(params, c, x, jnp.array(False), method="step"))
    start = _perturbed(model.initial_carry(), jax.random.key(2))
    for resets in RESET_PATTERNS:
        final, ys = scan(params, start, xs, resets)
        carry, reference = start, []
        for t in range(T):
            if resets[t]:
                carry = model.initial_carry()
            carry, y = step(carry, xs[t])
            reference.append(y)
        np.testing.assert_allclose(ys, np.stack(reference), atol=2e-5)
        for a, b in zip(jax.tree.leaves(final), jax.tree.leaves(carry), strict=True):
            np.testing.assert_allclose(a, b, atol=2e-5)

    resets = RESET_PATTERNS[0]
    other = xs.at[:5].set(jax.random.normal(jax.random.key(4), (5, 5)))
    _, ys = scan(params, model.initial_carry(), xs, resets)
    _, ys_other = scan(params, start, other, resets)
    np.testing.assert_allclose(ys[5:], ys_other[5:], atol=1e-5)
    assert not np.allclose(ys[:5], ys_other[:5], atol=1e-3)


@pytest.mark.parametrize("kind,dim", [("box", 4), ("categorical", 5)])
def test_shapes_and_checkpoint_round_trip(kind, dim, tmp_path):
    config = NetworkConfig(kind, dim, state_dim=3 + dim, num_layers=2, features=16)
    params = init_params(config, jax.random.key(0))
    path = tmp_path / "net.msgpack"
    path.write_bytes(params_to_bytes(config, params))
    assert path.stat().st_size < 4_000_000
    loaded_config, loaded = params_from_bytes(path.read_bytes())
    assert loaded_config == config
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(a, b)

    net = BeliefAgentNet(config)
    window = 7
    state = jax.random.uniform(jax.random.key(1), (window, 3 + dim))
    actions = jax.random.uniform(jax.random.key(2), (window, dim))
    outcomes = jax.random.normal(jax.random.key(3), (window,))
    resets = jnp.zeros(window, bool).at[0].set(True)
    carry, belief = net.apply(
        loaded, initial_carry(config), actions, outcomes, state, resets, method="encode"
    )
    assert belief.mean.shape == belief.log_std.shape == (window, config.latent_dim)
    latent = belief.mean[-1]
    policy = net.apply(loaded, latent, state[0], method="policy")
    if kind == "box":
        assert policy.mean.shape == policy.log_std.shape == (dim,)
    else:
        assert policy.shape == (dim,)
    assert net.apply(loaded, latent, state[0], method="value").shape == ()
    outcome = net.apply(loaded, latent, state[0], actions[0], method="outcome")
    assert outcome.mean.shape == outcome.log_std.shape == ()
    assert net.apply(loaded, latent, state[0], actions[0], method="next_state").mean.shape == (
        3 + dim,
    )
    scores = net.apply(loaded, latent, state[0], jnp.zeros((9, dim)), method="candidate_scores")
    assert scores.shape == (9,)

    # the step and the window agree on the last belief
    def one(carry, inputs):
        return net.apply(loaded, carry, *inputs, method="encode_step")

    _, step_beliefs = jax.jit(
        lambda: jax.lax.scan(one, initial_carry(config), (actions, outcomes, state, resets))
    )()
    step_belief = jax.tree.map(lambda x: x[-1], step_beliefs)
    np.testing.assert_allclose(step_belief.mean, belief.mean[-1], atol=1e-4)


def test_tanh_gaussian_density_integrates_to_one_on_the_unit_interval():
    dist = Gaussian(jnp.array([0.3]), jnp.array([-0.5]))
    grid = (jnp.arange(20000) + 0.5) / 20000
    density = jnp.exp(jax.vmap(lambda u: box_log_prob(dist, u[None], jnp.ones(1)))(grid))
    assert abs(float(density.mean()) - 1.0) < 2e-3
    samples = box_sample(
        jax.random.key(0), Gaussian(*(jnp.broadcast_to(p, (4000, 1)) for p in dist))
    )
    assert float(samples.min()) >= 0.0 and float(samples.max()) <= 1.0


def test_gaussian_kl_is_zero_only_for_equal_beliefs():
    p = Gaussian(jnp.array([0.0, 1.0]), jnp.array([0.0, -1.0]))
    q = Gaussian(jnp.array([0.5, 1.0]), jnp.array([0.0, 0.0]))
    assert float(gaussian_kl(p, p)) == pytest.approx(0.0, abs=1e-6)
    expected = 0.5 * 0.25 + 0.5 * (np.exp(-2.0) - 1.0 + 2.0)
    assert float(gaussian_kl(p, q)) == pytest.approx(expected, rel=1e-5)


def test_input_mixing_is_optional_and_old_configs_load_without_it():
    base = NetworkConfig("categorical", 3, state_dim=6, num_layers=1, features=8)
    old = base.to_json()
    del old["mix_widths"]  # a model card written before the field existed
    assert NetworkConfig.from_json(old) == base
    plain = init_params(base, jax.random.key(0))["params"]
    mixed_config = NetworkConfig("categorical", 3, 6, num_layers=1, features=8, mix_widths=(16,))
    mixed = init_params(mixed_config, jax.random.key(0))["params"]
    assert "mix_inputs" not in plain and "mix_inputs" in mixed
    assert NetworkConfig.from_json(mixed_config.to_json()) == mixed_config


def _memory_net(slots=4):
    config = NetworkConfig("box", 2, state_dim=3, num_layers=1, features=8, memory=slots)
    return config, BeliefAgentNet(config), init_params(config, jax.random.key(0))


def test_memory_keeps_the_inputs_since_the_last_reset_in_a_step_and_a_window():
    """The window (``encode``, ``memories``) and the step (``encode_step``) remember alike:
    after a reset, exactly the inputs that follow it, the last ``slots`` of them once the
    ring is full (slot order does not matter to the decoder)."""
    config, net, params = _memory_net(slots=4)
    actions = jax.random.uniform(jax.random.key(1), (T, 2))
    outcomes = jax.random.normal(jax.random.key(2), (T,))
    state = jnp.zeros((T, 3))
    for resets in RESET_PATTERNS:
        start = initial_carry(config)
        carry, _ = net.apply(params, start, actions, outcomes, state, resets, method="encode")

        def one(carry, inputs):
            carry, _ = net.apply(params, carry, *inputs, method="encode_step")
            return carry, carry.memory

        stepped, per_step = jax.lax.scan(one, start, (actions, outcomes, state, resets))
        window = memories(start, actions, outcomes, resets)
        for a, b, c in zip(*map(jax.tree.leaves, (per_step, window, stepped.memory)), strict=True):
            np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(a[-1], c)
        last_reset = int(np.flatnonzero(resets)[-1])
        kept = np.arange(last_reset + 1, T)[-4:]
        memory = carry.memory
        assert int(memory.count) == T - 1 - last_reset
        valid = np.asarray(memory.valid())
        got = sorted(np.asarray(memory.outcomes)[valid].tolist())
        np.testing.assert_allclose(got, sorted(np.asarray(outcomes)[kept].tolist()))


def test_the_outcome_decoder_attends_to_the_memory():
    """With ``memory`` the decoder reads the remembered outcomes (changing one moves the
    prediction, reordering the slots does not) and cannot run without them; an empty
    memory reads as nothing. Cards written before the field load with no memory."""
    config, net, params = _memory_net(slots=4)
    carry = initial_carry(config)
    actions = jnp.array([[0.1, 0.2], [0.5, 0.5], [0.9, 0.3], [0.4, 0.8]])
    outcomes = jnp.array([1.0, -0.5, 0.3, 2.0])
    resets = jnp.zeros(4, bool)
    full = memories(carry, actions, outcomes, resets)
    full = jax.tree.map(lambda x: x[-1], full)
    latent, state, query = jnp.zeros(config.latent_dim), jnp.zeros(3), jnp.array([0.45, 0.5])

    def predicted(memory):
        return float(net.apply(params, latent, state, query, memory, method="outcome").mean)

    changed = full._replace(outcomes=full.outcomes.at[1].set(3.0))
    reordered = full._replace(actions=full.actions[::-1], outcomes=full.outcomes[::-1])
    assert abs(predicted(changed) - predicted(full)) > 1e-4
    assert predicted(reordered) == pytest.approx(predicted(full), abs=1e-5)
    empty = carry.memory
    ignored = empty._replace(outcomes=empty.outcomes + 5.0)  # written, but no slot is valid
    assert predicted(ignored) == pytest.approx(predicted(empty), abs=1e-6)
    with pytest.raises(ValueError, match="memory"):
        net.apply(params, latent, state, query, method="outcome")

    old = NetworkConfig("box", 2, state_dim=3).to_json()
    del old["memory"]
    assert NetworkConfig.from_json(old).memory == 0
    assert initial_carry(NetworkConfig.from_json(old)).memory is None
    assert "memory_attention" in params["params"]
    loaded_config, loaded = params_from_bytes(params_to_bytes(config, params))
    assert loaded_config == config
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(a, b)
