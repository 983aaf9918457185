"""HIQL / GCIVL: losses against numpy, one jitted update, vmapped seeds, sampling, overfitting."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl.agents import AGENTS, GCIVLAgent, HIQLAgent, agent_config, make_agent
from mjx_gcrl.agents import common
from mjx_gcrl.agents.networks import Gaussian, GCValue

OBS, ACT, B = 4, 2, 16
TINY = dict(actor_hidden_dims=(16,), value_hidden_dims=(16,))


def close_in_scale(a, b, rtol=1e-4, scale=1e-5):
    """a == b elementwise to rtol, or to `scale` times b's largest magnitude: gradients summed
    in float32 over many terms round at the scale of their largest entries, so a small entry
    beside a large one carries that absolute error (one of 224 was 2.5e-6 off at 59's scale)."""
    b = np.asarray(b)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=scale * float(np.abs(b).max()))


def make_batch(key, b=B):
    ks = jax.random.split(key, 8)
    obs = jax.random.normal(ks[0], (b, OBS))
    at_goal = jnp.arange(b) % 4 == 0
    goals = jnp.where(at_goal[:, None], obs, jax.random.normal(ks[1], (b, OBS)))
    return {'observations': obs, 'next_observations': obs + 0.1 * jax.random.normal(ks[2], (b, OBS)),
            'actions': jnp.tanh(jax.random.normal(ks[3], (b, ACT))), 'value_goals': goals,
            'rewards': jnp.where(at_goal, 0.0, -1.0), 'masks': jnp.where(at_goal, 0.0, 1.0),
            'actor_goals': jax.random.normal(ks[4], (b, OBS)), 'low_actor_goals': jax.random.normal(ks[5], (b, OBS)),
            'high_actor_goals': jax.random.normal(ks[6], (b, OBS)),
            'high_actor_targets': jax.random.normal(ks[7], (b, OBS))}


def np_expectile(adv, diff, tau):
    return np.where(adv >= 0, tau, 1 - tau) * diff ** 2


def np_log_normal(x, mean):
    return np.sum(-0.5 * (x - mean) ** 2 - 0.5 * np.log(2 * np.pi), -1)


# ----------------------------------------------------------------------------------------
# Array-level losses.


def test_expectile_and_ivl_loss_against_numpy():
    v = np.array([[-1.0, -2.0, -3.0], [-1.5, -2.5, -2.0]])
    next_v_t = np.array([[-0.5, -1.0, -4.0], [-0.2, -1.5, -3.0]])
    v_t = np.array([[-1.2, -1.0, -3.5], [-0.8, -2.0, -3.1]])
    r, m, gamma, tau = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 0.0]), 0.9, 0.7
    loss, info = common.ivl_value_loss(jnp.array(v), jnp.array(next_v_t), jnp.array(v_t), jnp.array(r),
                                     jnp.array(m), gamma, tau)
    q = r + gamma * m * next_v_t.min(0)
    adv = q - v_t.mean(0)
    expect = sum(np_expectile(adv, r + gamma * m * next_v_t[h] - v[h], tau).mean() for h in range(2))
    assert (adv >= 0).any() and (adv < 0).any()  # both branches of the expectile weight are used
    np.testing.assert_allclose(loss, expect, rtol=1e-6)
    np.testing.assert_allclose(info['adv_mean'], adv.mean(), rtol=1e-6)
    np.testing.assert_allclose(common.expectile_loss(jnp.array([1.0, -1.0]), jnp.array([2.0, 2.0]), 0.9),
                               [0.9 * 4, 0.1 * 4], rtol=1e-6)


def test_awr_weights_and_loss_against_numpy():
    v = np.array([[0.0, -1.0, -2.0, 0.0], [0.0, -1.0, -1.0, 0.0]])
    nv = np.array([[1.0, -1.0, -1.0, 10.0], [0.0, -2.0, 0.0, 10.0]])
    w, adv = common.awr_weights(jnp.array(v), jnp.array(nv), 3.0)
    adv_np = nv.mean(0) - v.mean(0)
    np.testing.assert_allclose(adv, adv_np, rtol=1e-6)
    np.testing.assert_allclose(w, np.minimum(np.exp(3.0 * adv_np), 100.0), rtol=1e-6)
    assert float(w[3]) == 100.0
    logp = np.array([-1.0, -2.0, -0.5, -3.0])
    np.testing.assert_allclose(common.awr_loss(w, jnp.array(logp)), -np.mean(np.asarray(w) * logp), rtol=1e-6)


def test_gaussian():
    mean = jnp.array([[0.5, -0.5], [0.0, 1.0]])
    dist = Gaussian(mean=mean, log_std=jnp.zeros_like(mean))
    x = np.array([[0.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(dist.log_prob(jnp.array(x)), np_log_normal(x, np.asarray(mean)), rtol=1e-6)
    np.testing.assert_array_equal(dist.sample(jax.random.PRNGKey(0), 0.0), mean)
    # A Python 0 draws no noise (evaluation rollouts); a traced 0 draws it and scales it to 0.
    assert 'random_bits' not in str(jax.make_jaxpr(lambda k: dist.sample(k, 0.0))(jax.random.PRNGKey(0)))
    assert 'random_bits' in str(jax.make_jaxpr(dist.sample)(jax.random.PRNGKey(0), 0.0))
    np.testing.assert_array_equal(jax.jit(dist.sample)(jax.random.PRNGKey(0), 0.0), mean)
    s = dist.sample(jax.random.PRNGKey(0), 1.0)
    assert s.shape == mean.shape and not np.allclose(s, mean)


# ----------------------------------------------------------------------------------------
# Losses of the agents with hand-set network outputs.


def _constant_heads(value_params, c):
    """Zero the last layer of the value heads and set their biases: V_h = c_h."""
    last = max(k for k in value_params['heads'] if k.startswith('Dense'))
    head = dict(value_params['heads'])
    head[last] = {'kernel': jnp.zeros_like(head[last]['kernel']), 'bias': jnp.array(c, jnp.float32)[:, None]}
    return {**value_params, 'heads': head}


GCIVL = agent_config('gcivl', **TINY)
create_gcivl = jax.jit(lambda k: GCIVLAgent.create(k, OBS, ACT, GCIVL))


def test_gcivl_losses_with_hand_set_networks():
    agent = create_gcivl(jax.random.PRNGKey(0))
    mean = np.array([0.3, -0.2], np.float32)
    actor = dict(agent.params['actor'])
    actor['Dense_0'] = {'kernel': jnp.zeros_like(actor['Dense_0']['kernel']), 'bias': jnp.array(mean)}
    params = {'value': _constant_heads(agent.params['value'], [-2.0, -3.0]),
              'target_value': _constant_heads(agent.params['target_value'], [-1.0, -4.0]), 'actor': actor}
    agent = agent.replace(params=params)
    batch = make_batch(jax.random.PRNGKey(1))
    losses = jax.jit(lambda a, b: (a.value_loss(b, a.params), a.actor_loss(b, a.params)))
    (v_loss, _), (a_loss, a_info) = losses(agent, batch)
    r, m = np.asarray(batch['rewards']), np.asarray(batch['masks'])
    q = r + 0.99 * m * -4.0
    adv = q - (-2.5)
    expect = (np_expectile(adv, r + 0.99 * m * -1.0 - -2.0, 0.9).mean()
              + np_expectile(adv, r + 0.99 * m * -4.0 - -3.0, 0.9).mean())
    np.testing.assert_allclose(v_loss, expect, rtol=1e-5)
    # Constant V: advantage 0, weights exp(0) = 1, the loss is plain behaviour cloning.
    np.testing.assert_allclose(a_info['weight_mean'], 1.0, rtol=1e-6)
    expect = -np.mean(np_log_normal(np.asarray(batch['actions']), mean))
    np.testing.assert_allclose(a_loss, expect, rtol=1e-5)


# ----------------------------------------------------------------------------------------
# Updates.

PI_HIQL = agent_config('pi-hiql', **TINY)
create_pi_hiql = jax.jit(lambda k: HIQLAgent.create(k, OBS, ACT, PI_HIQL))
update = jax.jit(lambda agent, batch: agent.update(batch))


def _assert_finite(info):
    for k, v in info.items():
        assert np.isfinite(np.asarray(v)).all(), k


def test_pi_hiql_update_under_jit():
    agent = create_pi_hiql(jax.random.PRNGKey(0))
    new, info = update(agent, make_batch(jax.random.PRNGKey(1)))
    _assert_finite(info)
    assert {'value/loss', 'low_actor/loss', 'high_actor/loss', 'eikonal/loss', 'eikonal/residual_mean',
            'eikonal/grad_norm_mean'} <= set(info)
    assert float(info['eikonal/loss']) > 0
    old, cur = jax.device_get(agent.params), jax.device_get(new.params)  # numpy: no eager dispatch
    for name in ('value', 'low_actor', 'high_actor'):
        diffs = jax.tree_util.tree_map(lambda a, b: np.abs(a - b).max(), old[name], cur[name])
        assert max(jax.tree_util.tree_leaves(diffs)) > 0, name
    assert not np.array_equal(agent.rng, new.rng)
    # The target net is the target heads under the online phi: only the heads have a copy,
    # and it moves by tau towards the online heads of before the update (OGBench's order).
    assert set(cur['target_value']) == {'heads'}
    jax.tree_util.tree_map(np.testing.assert_array_equal, new.target_params['goal_rep'], cur['value']['goal_rep'])
    newer = jax.device_get(update(new, make_batch(jax.random.PRNGKey(2)))[0].params)
    moved = jax.tree_util.tree_map(lambda o, t: np.abs(o - t).max(), cur['value']['heads'], cur['target_value']['heads'])
    assert min(jax.tree_util.tree_leaves(moved)) > 0  # online and target differ: the next check can fail
    jax.tree_util.tree_map(lambda o, t, n: np.testing.assert_allclose(n, t + 0.005 * (o - t), rtol=1e-6, atol=1e-8),
                           cur['value']['heads'], cur['target_value']['heads'], newer['target_value']['heads'])


def test_vmapped_seeds_equal_separate_updates():
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    batches = [make_batch(k) for k in jax.random.split(jax.random.PRNGKey(3), 3)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *batches)
    agents = jax.jit(jax.vmap(lambda k: HIQLAgent.create(k, OBS, ACT, PI_HIQL)))(keys)
    new, info = jax.device_get(jax.jit(jax.vmap(lambda a, b: a.update(b)))(agents, stacked))
    agents = jax.device_get(agents)
    for i in range(3):
        single = create_pi_hiql(keys[i])
        ref, ref_info = jax.device_get(update(single, batches[i]))
        single = jax.device_get(single)
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a[i], b, rtol=1e-6, atol=1e-7), agents, single)
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a[i], b, rtol=1e-4, atol=1e-6), new, ref)
        for k in ref_info:
            np.testing.assert_allclose(info[k][i], ref_info[k], rtol=1e-4, atol=1e-6, err_msg=k)


@pytest.mark.parametrize('name', ['pi-hiql', 'gcivl'])
def test_update_options_give_the_same_updates(name):
    """fold_norm (part of each LayerNorm's work left to the next Dense: its affine step on
    the weights, or also its normalisation on the matmul's output) and frozen_kernel (the value net's passes without
    gradient as fused Pallas kernels, here in Pallas' interpreter) change how an update runs,
    not what it computes: the same parameters after several steps."""
    key, batches = jax.random.PRNGKey(6), [make_batch(k) for k in jax.random.split(jax.random.PRNGKey(7), 3)]
    out = {}
    for opts in ({}, {'fold_norm': 'none'}, {'fold_norm': 'output'}, {'frozen_kernel': 'interpret'}):
        cfg = agent_config(name, **opts, **TINY)
        agent = jax.jit(lambda k: make_agent(name, k, OBS, ACT, cfg))(key)
        if not opts:
            init = jax.device_get(agent.params)
        for b in batches:
            agent, info = update(agent, b)
        out[tuple(opts)] = jax.device_get((agent, info))
    base, base_info = out[()]
    moved = jax.tree_util.tree_map(lambda a, b: np.abs(a - b).max(), init, base.params)
    assert min(jax.tree_util.tree_leaves(moved)) > 0  # every leaf trained: the comparison is not vacuous
    for opts, (agent, info) in out.items():
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=str(opts)),
                               base.params, agent.params)
        for k in base_info:
            np.testing.assert_allclose(info[k], base_info[k], rtol=1e-5, atol=1e-6, err_msg=f'{opts} {k}')
    with pytest.raises(ValueError, match="unknown fold_norm 'scale'.*'weights', 'output'"):
        agent_config(name, fold_norm='scale')
    with pytest.raises(ValueError, match="unknown frozen_kernel 'triton'.*'xla', 'pallas', 'interpret'"):
        agent_config(name, frozen_kernel='triton')
    with pytest.raises(ValueError, match="needs layer_norm=True"):
        agent_config(name, frozen_kernel='pallas', layer_norm=False)


def test_gcivl_update_under_jit():
    agent = create_gcivl(jax.random.PRNGKey(4))
    new, info = jax.device_get(jax.jit(lambda a, b: a.update(b))(agent, make_batch(jax.random.PRNGKey(5))))
    _assert_finite(info)
    assert 'eikonal/loss' not in info and {'value/loss', 'actor/loss'} <= set(info)
    # The target moves by tau towards the online net of before the update (OGBench's order).
    cur = new.params
    newer = jax.device_get(jax.jit(lambda a, b: a.update(b))(new, make_batch(jax.random.PRNGKey(6)))[0].params)
    moved = jax.tree_util.tree_map(lambda o, t: np.abs(o - t).max(), cur['value'], cur['target_value'])
    assert min(jax.tree_util.tree_leaves(moved)) > 0
    jax.tree_util.tree_map(lambda o, t, n: np.testing.assert_allclose(n, t + 0.005 * (o - t), rtol=1e-6, atol=1e-8),
                           cur['value'], cur['target_value'], newer['target_value'])


def test_sample_actions():
    agent = create_pi_hiql(jax.random.PRNGKey(6))
    # Push the low actor's means outside [-1, 1] to see the clipping.
    low = dict(agent.params['low_actor'])
    low['Dense_0'] = {**low['Dense_0'], 'bias': jnp.array([5.0, -5.0])}
    agent = agent.replace(params={**agent.params, 'low_actor': low})
    batch = make_batch(jax.random.PRNGKey(7))
    obs, goals = batch['observations'], batch['value_goals']
    sample = jax.jit(lambda a, o, g, k, t: a.sample_actions(o, g, k, t))
    a = sample(agent, obs, goals, jax.random.PRNGKey(0), 0.0)
    assert a.shape == (B, ACT)
    np.testing.assert_allclose(a, np.tile([1.0, -1.0], (B, 1)))
    assert sample(agent, obs[0], goals[0], jax.random.PRNGKey(0), 1.0).shape == (ACT,)
    plain = create_pi_hiql(jax.random.PRNGKey(6))
    a0 = sample(plain, obs, goals, jax.random.PRNGKey(0), 0.0)
    np.testing.assert_array_equal(a0, sample(plain, obs, goals, jax.random.PRNGKey(1), 0.0))  # mode
    np.testing.assert_allclose(a0, plain.sample_actions(obs, goals), atol=1e-6)  # key None = mode (eager)
    a1 = sample(plain, obs, goals, jax.random.PRNGKey(0), 1.0)
    assert np.all(np.abs(a1) <= 1.0) and not np.allclose(a0, a1)
    gcivl = make_agent('gcivl', jax.random.PRNGKey(0), OBS, ACT, GCIVL)
    assert gcivl.sample_actions(obs[0], goals[0]).shape == (ACT,)


def _chain_batch(gamma, expectile):
    """A deterministic chain s0 -> s1 -> ... -> s5 (one-hot states), every (s_i, g = s_j),
    i <= j, with OGBench's rewards (-1, 0 at the goal) and masks; and a state b whose two
    transitions towards g = s5 lead to s1 or to s3. Returns the batch and the fixed point of
    the IVL backup: V*(s_i, s_j) = -(1 - gamma^(j - i)) / (1 - gamma), and V*(b, s5) the
    expectile of its two backups, expectile * (the larger) + (1 - expectile) * (the smaller)."""
    n, eye = 7, np.eye(7, dtype=np.float32)
    v_chain = lambda k: -(1 - gamma ** k) / (1 - gamma)  # noqa: E731
    rows = [(i, min(i + 1, 5), j) for i in range(6) for j in range(i, 6)] + [(6, 1, 5), (6, 3, 5)]
    s, nxt, g = (np.array(c) for c in zip(*rows))
    at_goal = s == g
    hi, lo = -1 + gamma * v_chain(2), -1 + gamma * v_chain(4)
    want = np.where(at_goal, 0.0, v_chain(g - s))
    want[s == 6] = expectile * hi + (1 - expectile) * lo
    b = len(rows)
    batch = {'observations': eye[s], 'next_observations': eye[nxt], 'value_goals': eye[g],
             'rewards': np.where(at_goal, 0.0, -1.0).astype(np.float32), 'masks': (~at_goal).astype(np.float32),
             'actions': np.zeros((b, ACT), np.float32)}
    for k in ('actor_goals', 'low_actor_goals', 'high_actor_goals', 'high_actor_targets'):
        batch[k] = eye[g]
    assert n == batch['observations'].shape[1]
    return jax.tree.map(jnp.asarray, batch), want, (hi, lo)


@pytest.mark.parametrize('name', ['hiql', 'gcivl'])
def test_value_learns_the_fixed_point_of_the_ivl_backup(name):
    """1000 updates on one small batch (a faster target, tau 0.05) bring the value net to the
    fixed point of the IVL backup on a chain: the discounted step counts, 0 at the goal, and
    at the branching state the agent's expectile (HIQL 0.7, GCIVL 0.9) of its two backups, not
    their mean or maximum; within 0.02 (measured: 1e-3) on both heads. (Adam on a loss
    already at 0 may jump later on; the step count is fixed.)"""
    gamma = 0.9
    cfg = agent_config(name, actor_hidden_dims=(16,), value_hidden_dims=(64, 64), discount=gamma, tau=0.05)
    batch, want, (hi, lo) = _chain_batch(gamma, cfg.expectile)
    agent = jax.jit(lambda k: make_agent(name, k, 7, ACT, cfg))(jax.random.PRNGKey(0))

    @jax.jit
    def train(agent):
        agent = jax.lax.fori_loop(0, 1000, lambda _, a: a.update(batch)[0], agent)
        return agent, agent.nets.value.apply({'params': agent.params['value']}, batch['observations'],
                                             batch['value_goals'])

    _, v = train(agent)
    v = np.asarray(v)  # [2 heads, B]
    assert v.shape == (2, len(want))
    np.testing.assert_allclose(v, np.broadcast_to(want, v.shape), atol=0.02)
    # the tolerance tells the expectile from the backups' mean and maximum
    assert min(abs(want[-1] - (hi + lo) / 2), abs(want[-1] - hi)) > 0.1


# ----------------------------------------------------------------------------------------
# Registry.


def test_registry():
    assert {'hiql', 'pi-hiql', 'gcivl', 'pi-gcivl'} <= set(AGENTS)  # the others: tests/test_zoo.py
    for name in ('pi-hiql', 'pi-gcivl'):
        eik = AGENTS[name][1].eikonal
        assert eik.weight == 1.0 and eik.speed == 'constant'
    assert AGENTS['hiql'][1].eikonal.weight == 0 and AGENTS['gcivl'][1].expectile == 0.9
    with pytest.raises(ValueError, match=', '.join(sorted(AGENTS))):
        make_agent('iql', jax.random.PRNGKey(0), OBS, ACT)
    cfg = agent_config('pi-hiql', value_hidden_dims=[8], eikonal={'speed': 'linear'})
    assert cfg.value_hidden_dims == (8,) and cfg.eikonal.weight == 1.0 and cfg.eikonal.speed == 'linear'
    with pytest.raises(ValueError, match='no field'):
        agent_config('hiql', alpha=3.0)
    with pytest.raises(ValueError, match='obs_dim'):
        make_agent('pi-hiql', jax.random.PRNGKey(0), OBS, ACT, agent_config('pi-hiql', eikonal={'obstacle': True}),
                   geometry=object())
    with pytest.raises(ValueError, match='SpeedGeometry'):
        make_agent('pi-gcivl', jax.random.PRNGKey(0), OBS, ACT, agent_config('pi-gcivl', eikonal={'speed': 'linear'}))
    assert math.isclose(AGENTS['hiql'][1].lr, 3e-4)


def test_hiql_batched_value_pass_equals_separate_calls():
    """actor_value_pass runs the frozen value net once on 5 stacked (state, goal) pairs; the
    actor losses and their gradients must equal those from one call per pair."""
    cfg = agent_config('hiql', **TINY)
    agent = jax.jit(lambda k: HIQLAgent.create(k, OBS, ACT, cfg))(jax.random.PRNGKey(3))
    batch = make_batch(jax.random.PRNGKey(4))
    value = agent.params['value']
    v = lambda s, g: agent.nets.value.apply({'params': value}, s, g)
    rep = lambda s, g: agent.nets.value.apply({'params': value}, s, g, method=GCValue.rep)
    obs, nxt = batch['observations'], batch['next_observations']
    lg, hg, tg = batch['low_actor_goals'], batch['high_actor_goals'], batch['high_actor_targets']
    pre = jax.jit(agent.actor_value_pass)(batch)
    for k, ref in dict(low_v=v(obs, lg), low_next_v=v(nxt, lg), low_rep=rep(obs, lg), high_v=v(obs, hg),
                       high_target_v=v(tg, hg), high_target_rep=rep(obs, tg)).items():
        np.testing.assert_allclose(pre[k], ref, rtol=1e-5, atol=1e-6, err_msg=k)
    # The losses computed from separate calls (the plain definition) and from the pass agree.
    w_low = jnp.minimum(jnp.exp(3.0 * (v(nxt, lg).mean(0) - v(obs, lg).mean(0))), 100.0)

    def low_ref(p):
        dist = agent.nets.low_actor.apply({'params': p}, jnp.concatenate([obs, rep(obs, lg)], -1))
        return -jnp.mean(w_low * dist.log_prob(batch['actions']))

    g_ref = jax.grad(low_ref)(agent.params['low_actor'])
    g_new = jax.grad(lambda p: agent.low_actor_loss(batch, {'low_actor': p})[0])(agent.params['low_actor'])
    jax.tree.map(close_in_scale, g_new, g_ref)
    np.testing.assert_allclose(agent.low_actor_loss(batch, agent.params)[0], low_ref(agent.params['low_actor']),
                               rtol=1e-5)


@pytest.mark.parametrize('name,variant,obstacle', [('pi-hiql', 'eikonal', False), ('pi-gcivl', 'hjb', False),
                                                    ('pi-hiql', 'eikonal', True)])
def test_shared_value_forward_equals_separate_terms(name, variant, obstacle):
    """The value loss reads V(s, g) from the Eikonal term's forward pass, and input gradients
    (also at the obstacle term's wall points) come from the per-head reverse pass; loss and
    gradients must equal the plain sum of separately computed terms (value loss with its own
    pass, actor losses, eikonal_loss with jax.jacrev's input gradients)."""
    from mjx_gcrl.agents import eikonal
    from mjx_gcrl.env import mazes
    cfg = agent_config(name, eikonal={'variant': variant, 'obstacle': obstacle}, **TINY)
    batch = make_batch(jax.random.PRNGKey(6))
    geometry = None
    if obstacle:  # the obstacle term needs 2-d states (a point maze) and wall cells
        batch = {k: v[:, :2] if v.ndim == 2 and v.shape[-1] == OBS else v for k, v in batch.items()}
        geometry = eikonal.make_geometry(mazes.load_maze('tiny'), np.asarray(batch['observations']))
    obs_dim = batch['observations'].shape[-1]
    agent = jax.jit(lambda k: make_agent(name, k, obs_dim, ACT, cfg, geometry))(jax.random.PRNGKey(5))
    key = jax.random.PRNGKey(7)

    def value_fn(p, s, g):
        return agent.nets.value.apply({'params': p}, s, g)

    def reference(p):
        actors = ([agent.low_actor_loss, agent.high_actor_loss] if isinstance(agent, HIQLAgent)
                  else [agent.actor_loss])
        total = agent.value_loss(batch, p)[0] + sum(fn(batch, p)[0] for fn in actors)
        return total + eikonal.eikonal_loss(value_fn, p['value'], batch, cfg.eikonal, geometry, key)[0]

    params = common.trainable(agent.params)
    (loss, info), grads = jax.jit(jax.value_and_grad(lambda p: agent.total_loss(batch, p, key), has_aux=True))(params)
    ref_loss, ref_grads = jax.jit(jax.value_and_grad(reference))(params)
    assert float(info['eikonal/loss']) > 0
    assert ('eikonal/obstacle_loss' in info) == obstacle
    np.testing.assert_allclose(loss, ref_loss, rtol=1e-5)
    jax.tree.map(close_in_scale, grads, ref_grads)


@pytest.mark.parametrize('rep_dim', [None, 3])
def test_value_and_state_gradients_equal_jacrev(rep_dim):
    """The per-head reverse pass gives V and grad_s V exactly as jax.jacrev over the heads,
    with and without the goal representation phi; and so do their parameter gradients."""
    from mjx_gcrl.agents import eikonal
    from mjx_gcrl.agents.networks import GCValue, value_and_state_gradients
    net = GCValue((16, 16), rep_dim=rep_dim)
    batch = make_batch(jax.random.PRNGKey(8))
    s, g = batch['observations'], batch['value_goals']
    params = jax.jit(net.init)(jax.random.PRNGKey(9), s, g)['params']

    def value_fn(p, s_, g_):
        return net.apply({'params': p}, s_, g_)

    v, grads = jax.jit(lambda p: value_and_state_gradients(net, p, s, g))(params)
    np.testing.assert_allclose(v, value_fn(params, s, g), rtol=1e-5, atol=1e-6)
    ref = jax.jit(lambda p: eikonal.input_gradients(value_fn, p, s, g))(params)
    assert grads.shape == ref.shape == (2, B, OBS)
    np.testing.assert_allclose(grads, ref, rtol=1e-5, atol=1e-6)
    assert np.abs(np.asarray(grads[0] - grads[1])).max() > 1e-4  # the heads differ: no mixing hides here

    def sq(fn):
        return jax.jit(jax.grad(lambda p: jnp.sum(fn(p) ** 2)))(params)
    jax.tree.map(close_in_scale,
                 sq(lambda p: value_and_state_gradients(net, p, s, g)[1]),
                 sq(lambda p: eikonal.input_gradients(value_fn, p, s, g)))
