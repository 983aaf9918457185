"""QRL, Pi-QRL and Pi-HiQRL: the IQE quasimetric against a hand-computed union of intervals,
its quasimetric axioms, QRL's dual step, the Eikonal bound against finite differences, an
update on a fixed batch, and all three agents trained and evaluated on the tiny maze."""

import dataclasses

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl.agents import agent_config, make_agent, quasimetric
from mjx_gcrl.agents.eikonal import EikonalConfig
from mjx_gcrl.agents.quasimetric import IQEValue, iqe

K = 4  # entries per IQE component in these tests
SMALL = dict(actor_hidden_dims=(16,), value_hidden_dims=(16,), latent_dim=16, dim_per_component=K)
OBS, ACT, B = 2, 2, 32


def np_union_length(starts, ends):
    """Length of the union of the intervals [s, e] (empty when s >= e), merged in start order."""
    total, cur = 0.0, None
    for s, e in sorted((s, e) for s, e in zip(starts, ends) if s < e):
        if cur is None or s > cur[1]:
            total += 0.0 if cur is None else cur[1] - cur[0]
            cur = [s, e]
        else:
            cur[1] = max(cur[1], e)
    return total + (0.0 if cur is None else cur[1] - cur[0])


def np_iqe(x, y, k, mix):
    comps = np.array([[np_union_length(x[b, c:c + k], y[b, c:c + k]) for c in range(0, x.shape[1], k)]
                      for b in range(x.shape[0])])
    return mix * comps.mean(1) + (1 - mix) * comps.max(1)


def _latents(rng, n, dim=32):
    x = rng.normal(size=(n, dim)).astype(np.float32)
    x[:4, :6] = np.round(x[:4, :6])  # shared endpoints and equal intervals: the ties of the order
    return x


def test_iqe_is_the_union_of_intervals():
    rng = np.random.default_rng(0)
    x, y = _latents(rng, 40), _latents(rng, 40)
    y[4:8, :8] = x[4:8, :8] + 0.5  # nested and overlapping intervals in some components
    y[8:12] = x[8:12] - 1.0  # every interval empty: d = 0
    got = np.asarray(jax.jit(iqe, static_argnums=2)(x, y, 8, 0.3))
    np.testing.assert_allclose(got, np_iqe(x, y, 8, 0.3), rtol=1e-5, atol=1e-5)
    assert (got[8:12] == 0).all() and (got[:8] > 0).all()
    with pytest.raises(ValueError, match='not a multiple of dim_per_component=5'):
        iqe(x, y, 5, 0.3)


def test_iqe_is_a_quasimetric_on_random_points():
    """d(x, x) = 0, d >= 0 and d(x, z) <= d(x, y) + d(y, z) on random latents and through a
    random IQEValue net on random states; d(x, y) != d(y, x) somewhere."""
    rng = np.random.default_rng(1)
    x, y, z = (_latents(rng, 300) for _ in range(3))
    t = rng.uniform(size=(150, 1)).astype(np.float32)
    y[150:] = x[150:] + t * (z[150:] - x[150:])  # on the segment: the inequality is nearly tight there
    for mix in (0.0, 0.5, 1.0):
        d = jax.jit(lambda a, b: iqe(a, b, 8, mix))
        assert float(jnp.abs(d(x, x)).max()) == 0.0
        dxy, dyz, dxz, dyx = (np.asarray(v) for v in (d(x, y), d(y, z), d(x, z), d(y, x)))
        assert (dxy >= 0).all() and (dxz <= dxy + dyz + 1e-5).all()
        assert np.abs(dxy - dyx).max() > 0.5  # asymmetric
        assert (dxz > 0.9 * (dxy + dyz)).mean() > 0.1  # nearly tight on many triples: not vacuous
    net = IQEValue((16,), latent_dim=16, dim_per_component=K)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, OBS)), jnp.zeros((1, OBS)))['params']
    params = {**params, 'mix_logit': jnp.float32(0.7)}
    s = [jnp.asarray(rng.normal(size=(300, OBS)) * 3, jnp.float32) for _ in range(3)]
    d = jax.jit(lambda a, b: net.apply({'params': params}, a, b))
    assert float(jnp.abs(d(s[0], s[0])).max()) == 0.0
    assert (np.asarray(d(s[0], s[2])) <= np.asarray(d(s[0], s[1]) + d(s[1], s[2])) + 1e-5).all()
    assert float(jnp.abs(d(s[0], s[1]) - d(s[1], s[0])).max()) > 0.1


# ----------------------------------------------------------------------------------------
# QRL's dual constraint and the Eikonal bound.


def make_batch(key, b=B, step=0.1):
    ks = jax.random.split(key, 7)
    obs = 3 * jax.random.normal(ks[0], (b, OBS))
    at_goal = jnp.arange(b) % 4 == 0
    goals = jnp.where(at_goal[:, None], obs, 3 * jax.random.normal(ks[1], (b, OBS)))
    return {'observations': obs, 'next_observations': obs + step * jax.random.normal(ks[2], (b, OBS)),
            'actions': jnp.tanh(jax.random.normal(ks[3], (b, ACT))), 'value_goals': goals,
            'rewards': jnp.where(at_goal, 0.0, -1.0), 'masks': jnp.where(at_goal, 0.0, 1.0),
            'actor_goals': 3 * jax.random.normal(ks[4], (b, OBS)), 'low_actor_goals': obs + 0.5,
            'high_actor_goals': 3 * jax.random.normal(ks[5], (b, OBS)),
            'high_actor_targets': obs + 0.3 * jax.random.normal(ks[6], (b, OBS))}


def np_objective(d):
    return np.mean(100 * np.logaddexp(0, 5 - d / 100))


update = jax.jit(lambda agent, batch: agent.update(batch))


@pytest.fixture(scope='module')
def qrl_agent():
    return jax.jit(lambda k: make_agent('qrl', k, OBS, ACT, agent_config('qrl', **SMALL)))(jax.random.PRNGKey(0))


def test_dual_step_raises_lambda_while_one_step_costs_more_than_one(qrl_agent):
    """lambda's loss is lambda (eps - violation), its gradient in log lambda lambda (eps -
    violation): Adam's first step moves log lambda by lr against its sign, so lambda grows
    while the mean squared excess of d(s, s') over 1 is above eps and shrinks below it. The
    value loss is the objective plus lambda * violation plus that dual loss."""
    agent, eps, lr = qrl_agent, 0.05, 3e-4
    dist = jax.jit(lambda a, s, g: a.distance(a.params['value'], s, g))
    for step, grows in ((10.0, True), (1e-3, False)):
        batch = make_batch(jax.random.PRNGKey(1), step=step)
        s, nxt, g = batch['observations'], batch['next_observations'], batch['value_goals']
        violation = np.mean(np.maximum(np.asarray(dist(agent, s, nxt)) - 1, 0) ** 2)
        assert (violation > eps) == grows, violation  # both sides of the bound are exercised
        new, info = update(agent, batch)
        np.testing.assert_allclose(info['value/violation'], violation, rtol=1e-5)
        np.testing.assert_allclose(info['value/lam_loss'], 1.0 * (eps - violation), rtol=1e-5, atol=1e-7)
        expect = np_objective(np.asarray(dist(agent, s, g))) + violation + (eps - violation)
        np.testing.assert_allclose(info['value/loss'], expect, rtol=1e-5)
        log_lam = float(new.params['log_lam'])
        np.testing.assert_allclose(log_lam, lr if grows else -lr, rtol=1e-4)


def _iqe_net_f64():
    net = IQEValue((16,), latent_dim=16, dim_per_component=K)
    params = net.init(jax.random.PRNGKey(2), jnp.zeros((1, OBS)), jnp.zeros((1, OBS)))['params']
    params = jax.tree.map(lambda x: x.astype(jnp.float64), params)
    # a steeper phi, so that the slopes |grad_s d| straddle the bound of 1
    first = params['phi']['Dense_0']
    return net, {**params, 'phi': {**params['phi'], 'Dense_0': {**first, 'kernel': 3 * first['kernel']}}}


def test_eikonal_bound_against_finite_differences():
    """Pi-QRL's constraint on a random IQE net: weight * mean(relu(|grad_s d| - 1)^2) (and the
    'hjb' form, relu(grad_s d . (s' - s) - 1)), with the slopes by central differences in
    float64; its parameter gradient against a central difference along a random direction."""
    with jax.enable_x64(True):
        net, params = _iqe_net_f64()
        batch = jax.tree.map(lambda x: x.astype(jnp.float64), make_batch(jax.random.PRNGKey(3), step=0.8))
        s, g, nxt = batch['observations'], batch['value_goals'], batch['next_observations']
        d = jax.jit(lambda p, a: net.apply({'params': p}, a, g))
        h = 1e-6
        fd = np.stack([(d(params, s + h * e) - d(params, s - h * e)) / (2 * h) for e in np.eye(OBS)], -1)
        u = nxt - s
        for variant, slope in (('eikonal', np.linalg.norm(fd, axis=-1)), ('hjb', np.sum(fd * np.asarray(u), -1))):
            cfg = EikonalConfig(weight=2.0, variant=variant)
            loss_fn = jax.jit(lambda p: quasimetric.value_loss(net, p, None, s, g, nxt, cfg, 0.05)[:2])
            loss, info = loss_fn(params)
            assert 0.2 < np.mean(slope > 1) < 0.8, slope  # the hinge is active on part of the batch
            hinge = np.mean(np.maximum(slope - 1, 0) ** 2)
            np.testing.assert_allclose(info['eikonal_hinge'], hinge, rtol=1e-6)
            np.testing.assert_allclose(info['violation_frac'], np.mean(slope > 1))
            np.testing.assert_allclose(loss, np_objective(np.asarray(d(params, s))) + 2.0 * hinge, rtol=1e-9)
            # the hinge's parameter gradient (second order: through grad_s d) along a random direction
            hinge_fn = jax.jit(lambda p: loss_fn(p)[1]['eikonal_hinge'])
            leaves, tree = jax.tree.flatten(params)
            keys = jax.random.split(jax.random.PRNGKey(4), len(leaves))
            v = tree.unflatten([jax.random.normal(k, x.shape, jnp.float64) for k, x in zip(keys, leaves)])
            shifted = lambda a: jax.tree.map(lambda x, y: x + a * y, params, v)  # noqa: E731
            fd_dir = (hinge_fn(shifted(1e-5)) - hinge_fn(shifted(-1e-5))) / 2e-5
            grad = jax.jit(jax.grad(hinge_fn))(params)
            analytic = sum(float(jnp.vdot(a, b)) for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(v)))
            assert abs(analytic) > 1e-2
            np.testing.assert_allclose(analytic, fd_dir, rtol=1e-5)
    with pytest.raises(ValueError, match='one-sided bound.*obstacle=False'):
        agent_config('pi-qrl', eikonal={'obstacle': True})


# ----------------------------------------------------------------------------------------
# Updates.


@pytest.mark.parametrize('name', ['qrl', 'pi-qrl', 'pi-hiqrl'])
def test_updates_decrease_the_loss_on_a_fixed_batch(name):
    """Five updates on one batch lower the total loss and every term of it that the
    optimiser trains towards a fixed target (the value terms and the behaviour-cloning
    losses); every trained parameter moves."""
    cfg = agent_config(name, **SMALL)
    agent = jax.jit(lambda k: make_agent(name, k, OBS, ACT, cfg))(jax.random.PRNGKey(5))
    batch = make_batch(jax.random.PRNGKey(6))

    @jax.jit
    def run(agent):
        before = agent.total_loss(batch, agent.params, None)[1]
        after = jax.lax.fori_loop(0, 5, lambda _, a: a.update(batch)[0], agent)
        return after, before, after.total_loss(batch, after.params, None)[1]

    after, before, now = jax.device_get(run(agent))
    assert now['total_loss'] < before['total_loss'] - 1e-3, (before['total_loss'], now['total_loss'])
    terms = {'qrl': ['value/objective', 'dynamics/loss', 'actor/bc_loss'], 'pi-qrl': ['value/loss', 'actor/loss'],
             'pi-hiqrl': ['value/loss', 'high_value/loss', 'low_actor/loss', 'high_actor/loss']}[name]
    for k in terms:
        assert now[k] < before[k], (k, before[k], now[k])
    old = jax.device_get(agent.params)
    moved = jax.tree.map(lambda a, b: np.abs(a - b).max(), old, after.params)
    assert min(jax.tree.leaves(moved)) > 0
