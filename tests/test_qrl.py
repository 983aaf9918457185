"""QRL, Pi-QRL and Pi-HiQRL: the IQE quasimetric against a hand-computed union of intervals,
its quasimetric axioms, QRL's dual step, the Eikonal bound against finite differences, an
update on a fixed batch, and all three agents trained and evaluated on the tiny maze."""

import functools
import os

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl import checkpoint, data, evaluate, runner, trainer
from mjx_gcrl.agents import agent_config, make_agent, quasimetric
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.evaluate_run import restore_run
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
    dist = jax.jit(lambda a, b, mix: iqe(a, b, 8, mix))
    for mix in (0.0, 0.5, 1.0):
        d = lambda a, b: dist(a, b, mix)  # noqa: E731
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
losses = jax.jit(lambda agent, batch: agent.total_loss(batch, agent.params, None)[1])


@functools.lru_cache(maxsize=None)
def small_agent(name):
    """Agent `name` with SMALL networks, created once per process (the tests of one agent
    then share one compile of `update`)."""
    return jax.jit(lambda k: make_agent(name, k, OBS, ACT, agent_config(name, **SMALL)))(jax.random.PRNGKey(0))


@pytest.fixture
def qrl_agent():
    return small_agent('qrl')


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


def test_qrl_actor_is_ddpg_bc_through_the_latent_dynamics(qrl_agent):
    """QRL's actor loss: Q(s, a, g) = -d(phi(s) + f(phi(s), a), phi(g)) at a = clip(mode),
    normalised by mean|Q|, plus alpha times the data actions' negative log-likelihood; its
    gradient reaches the actor only (the value net, the dynamics model and lambda are held)."""
    agent, batch = qrl_agent, make_batch(jax.random.PRNGKey(7))
    loss_and_grad = jax.jit(lambda a: jax.value_and_grad(lambda p: a.actor_loss(batch, p), has_aux=True)(a.params))
    (loss, info), grads = loss_and_grad(agent)
    value, net = agent.params['value'], agent.nets.value
    mean = np.asarray(agent.nets.actor.apply({'params': agent.params['actor']},
                                             jnp.concatenate([batch['observations'], batch['actor_goals']], -1)).mean)
    z = net.apply({'params': value}, batch['observations'], method=IQEValue.encode)
    zg = net.apply({'params': value}, batch['actor_goals'], method=IQEValue.encode)
    step = agent.nets.dynamics.apply({'params': agent.params['dynamics']},
                                     jnp.concatenate([z, jnp.clip(mean, -1, 1)], -1))
    q = -np.asarray(net.apply({'params': value}, z + step, zg, method=IQEValue.distance))
    a = np.asarray(batch['actions'])
    log_prob = np.sum(-0.5 * (a - mean) ** 2 - 0.5 * np.log(2 * np.pi), -1)
    assert (q < 0).all() and np.abs(mean).max() < 1
    np.testing.assert_allclose(loss, -q.mean() / np.abs(q).mean() - 0.003 * log_prob.mean(), rtol=1e-5)
    np.testing.assert_allclose(info['q_mean'], q.mean(), rtol=1e-5)
    norms = {k: max(float(np.abs(x).max()) for x in jax.tree.leaves(v)) for k, v in jax.device_get(grads).items()}
    assert norms['actor'] > 0 and norms['value'] == norms['dynamics'] == norms['log_lam'] == 0, norms


SCALE = 3.5


def _iqe_net_f64():
    net = IQEValue((16,), latent_dim=16, dim_per_component=K, dtype=jnp.float64)
    params = net.init(jax.random.PRNGKey(2), jnp.zeros((1, OBS)), jnp.zeros((1, OBS)))['params']
    params = jax.tree.map(lambda x: x.astype(jnp.float64), params)
    # phi's output layer scaled (d scales with it), so that the slopes |grad_s d| straddle the bound of 1
    last = {k: SCALE * v for k, v in params['phi']['Dense_1'].items()}
    return net, {**params, 'phi': {**params['phi'], 'Dense_1': last}}


def test_eikonal_bound_against_finite_differences():
    """Pi-QRL's constraint on a random IQE net: weight * mean(relu(|grad_s d| - 1)^2) (and the
    'hjb' form, relu(grad_s d . (s' - s) - 1)), with the slopes by central differences in
    float64; its parameter gradient against a central difference along a random direction."""
    with jax.enable_x64(True):
        net, params = _iqe_net_f64()
        batch = jax.tree.map(lambda x: x.astype(jnp.float64), make_batch(jax.random.PRNGKey(3), step=2.5))
        # goals away from the states: at s = g, d has its kink (the minimum 0) and no gradient
        s, g, nxt = batch['observations'], batch['actor_goals'], batch['next_observations']
        d = jax.jit(lambda p, a: net.apply({'params': p}, a, g))
        h = 1e-6
        fd = np.stack([(d(params, s + h * e) - d(params, s - h * e)) / (2 * h) for e in np.eye(OBS)], -1)
        u = nxt - s
        leaves, tree = jax.tree.flatten(params)
        keys = jax.random.split(jax.random.PRNGKey(4), len(leaves))
        v = tree.unflatten([jax.random.normal(k, x.shape, jnp.float64) for k, x in zip(keys, leaves)])
        shifted = lambda a: jax.tree.map(lambda x, y: x + a * y, params, v)  # noqa: E731
        for variant, slope in (('eikonal', np.linalg.norm(fd, axis=-1)), ('hjb', np.sum(fd * np.asarray(u), -1))):
            cfg = EikonalConfig(weight=2.0, variant=variant)
            def loss_and_hinge_gradient(p, cfg=cfg):
                """The loss and info, and the hinge's parameter gradient (second order: through grad_s d)."""
                hinge = lambda q: quasimetric.value_loss(net, q, None, s, g, nxt, cfg, 0.05)[1]['eikonal_hinge']  # noqa
                return quasimetric.value_loss(net, p, None, s, g, nxt, cfg, 0.05)[:2], jax.grad(hinge)(p)

            run = jax.jit(loss_and_hinge_gradient)
            (loss, info), grad = run(params)
            assert 0.2 < np.mean(slope > 1) < 0.8, slope  # the hinge is active on part of the batch
            hinge = np.mean(np.maximum(slope - 1, 0) ** 2)
            np.testing.assert_allclose(info['eikonal_hinge'], hinge, rtol=1e-6)
            np.testing.assert_allclose(info['violation_frac'], np.mean(slope > 1))
            np.testing.assert_allclose(loss, np_objective(np.asarray(d(params, s))) + 2.0 * hinge, rtol=1e-9)
            # along a random direction of the parameters, against a central difference
            fd_dir = (run(shifted(1e-5))[0][1]['eikonal_hinge'] - run(shifted(-1e-5))[0][1]['eikonal_hinge']) / 2e-5
            analytic = sum(float(jnp.vdot(a, b)) for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(v)))
            assert abs(analytic) > 1e-2
            np.testing.assert_allclose(analytic, fd_dir, rtol=1e-5)
    with pytest.raises(ValueError, match='one-sided bound.*obstacle=False'):
        agent_config('pi-qrl', eikonal={'obstacle': True})


# ----------------------------------------------------------------------------------------
# Updates.



VALUE_TERMS = {'qrl': ['value/objective', 'dynamics/loss'], 'pi-qrl': ['value/loss'],
               'pi-hiqrl': ['value/loss', 'high_value/loss']}
ACTOR_TERMS = {'qrl': ['-actor/q_mean'], 'pi-qrl': ['actor/loss'], 'pi-hiqrl': ['low_actor/loss', 'high_actor/loss']}


@pytest.mark.parametrize('name', ['qrl', 'pi-qrl', 'pi-hiqrl'])
def test_updates_decrease_the_loss_on_a_fixed_batch(name):
    """Five updates on one batch lower the total loss and the value terms; the actors' losses,
    read with the value nets of before (which the actors' targets come from), fall too (for
    QRL's DDPG+BC actor its loss is 1 + the BC term whatever Q is: its Q rises). Every
    trained parameter moves."""
    agent, batch = small_agent(name), make_batch(jax.random.PRNGKey(6))
    after = agent
    for _ in range(5):
        after = update(after, batch)[0]
    actors = agent.replace(params={**agent.params, **{k: v for k, v in after.params.items() if 'actor' in k}})
    before, now, actors = (jax.device_get(losses(a, batch)) for a in (agent, after, actors))
    assert now['total_loss'] < before['total_loss'] - 1e-3, (before['total_loss'], now['total_loss'])
    value = lambda info, k: -info[k[1:]] if k[0] == '-' else info[k]  # noqa: E731
    for k in VALUE_TERMS[name]:
        assert value(now, k) < value(before, k), (k, before[k], now[k])
    for k in ACTOR_TERMS[name]:
        assert value(actors, k) < value(before, k), (k, value(before, k), value(actors, k))
    moved = jax.tree.map(lambda a, b: np.abs(a - b).max(), jax.device_get(agent.params), jax.device_get(after.params))
    assert min(jax.tree.leaves(moved)) > 0


# ----------------------------------------------------------------------------------------
# Registry, presets and train.py.


def test_train_py_takes_the_agents_with_their_presets(monkeypatch):
    """`train.py --agent NAME` reaches the runner with NAME, and the Trainer's presets are
    OGBench's per dataset: QRL's DDPG+BC alpha per body (ant explore apart) and its value
    goals (random states only, for pi-qrl too); Pi-QRL's AWR alpha 3; Pi-HiQRL's HIQL sampler
    and explore alphas; the Eikonal switch turns the bound into QRL's multiplier."""
    import importlib.util

    from mjx_gcrl import config
    spec = importlib.util.spec_from_file_location('_train_cli', os.path.join(os.path.dirname(__file__), '..', 'train.py'))
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    seen = []

    def fake_run(cfg):
        seen.append(cfg)
        raise ValueError('stop here')
    monkeypatch.setattr(runner, 'train_run', fake_run)
    for name in NAMES:
        with pytest.raises(SystemExit, match='stop here'):
            train.main(['--agent', name, '--env', 'pointmaze-tiny-navigate', '--latent-dim', '32'])
    assert [c.agent for c in seen] == list(NAMES) and {c.latent_dim for c in seen} == {32}

    def presets(env, agent, **kw):
        return config.presets(TrainConfig(env=env, agent=agent, **kw))

    for env, alpha in (('pointmaze-medium-navigate', 0.0003), ('antmaze-large-stitch', 0.003),
                       ('antmaze-medium-explore', 0.001)):
        a, smp = presets(env, 'qrl')
        assert a.alpha == alpha and a.actor_loss == 'ddpgbc' and a.latent_dim == 512 and not a.eikonal.enabled
        assert (smp.value_p_curgoal, smp.value_p_trajgoal, smp.value_p_randomgoal) == (0.0, 0.0, 1.0)
    a, smp = presets('antmaze-medium-explore', 'pi-qrl')
    assert (a.actor_loss, a.alpha, a.eikonal.weight) == ('awr', 3.0, 1.0) and smp.value_p_randomgoal == 1.0
    assert (smp.actor_p_trajgoal, smp.actor_p_randomgoal) == (0.0, 1.0)
    a, smp = presets('antmaze-medium-explore', 'pi-hiqrl')
    assert (a.low_alpha, a.high_alpha, a.high_level_dims, a.eikonal.weight) == (10.0, 10.0, 2, 1.0)
    assert (smp.value_p_curgoal, smp.value_p_trajgoal, smp.value_p_randomgoal) == (0.2, 0.5, 0.3)
    a, _ = presets('pointmaze-tiny-navigate', 'pi-hiqrl', eikonal_weight=0.0, latent_dim=24)
    assert not a.eikonal.enabled and a.latent_dim == 24
    with pytest.raises(ValueError, match="agent 'hiql' has no latent space.*crl, pi-hiqrl, pi-qrl, qrl"):
        presets('pointmaze-tiny-navigate', 'hiql', latent_dim=24)
    with pytest.raises(ValueError, match='unknown agent .*pi-hiqrl, pi-qrl, qrl'):
        config.check(TrainConfig(agent='iqe'))


# ----------------------------------------------------------------------------------------
# End to end on the tiny maze: train.py's host loop (interrupted and resumed), eval.py's
# restore, and an MJX evaluation of the three agents against their untrained selves.

NAMES = ('qrl', 'pi-qrl', 'pi-hiqrl')
STEPS, CHUNK = 1200, 200
TINY = dict(env='pointmaze-tiny-navigate', seeds=1, batch_size=128, hidden_dims=(64, 64), latent_dim=64,
            train_steps=STEPS, eval_interval=STEPS - CHUNK, log_interval=CHUNK, checkpoint_interval_s=0,
            eval_episodes=10, eval_episode_length=100, progress=False)
LEAST = {'qrl': 0.4, 'pi-qrl': 0.25, 'pi-hiqrl': 0.25}
"""Success each agent must reach (seed 0, 50 episodes) after STEPS updates."""
_mjx_evaluate = evaluate.make_evaluate  # the real evaluator, before the host loop's is replaced


class _Either(flax.struct.PyTreeNode):
    """One of several agents, picked by `index`: a batch of these (one row per agent) runs
    every agent's policy through one compiled MJX rollout, so the physics compiles once."""

    agents: tuple
    index: jax.Array

    def sample_actions(self, observations, goals, key=None, temperature=0.0):
        return jax.lax.switch(self.index, [lambda a=a: a.sample_actions(observations, goals, key, temperature)
                                           for a in self.agents])


def _no_physics_evaluate(env, num_episodes, episode_length=None, mesh=None):
    """For the host loop's evaluations (not what is measured here): the policy's action at
    each task's start, no rollout."""
    def run(policy, key):
        a = jax.vmap(policy)(env.task_init, env.task_goal, jax.random.split(key, env.num_tasks))
        per_task = 0.5 + 0.5 * jnp.tanh(a.sum(-1))
        return dict(success=per_task.mean(), per_task=per_task, steps=jnp.zeros(env.num_tasks))
    return run


@pytest.fixture(scope='module')
def tiny_runs(tiny_dataset_dir, tmp_path_factory):
    """Each agent trained STEPS updates by the runner (train.py's path), interrupted after the
    checkpoint before the last chunk and resumed; the resumed run's state against the last
    chunk run in memory from that checkpoint; the final checkpoint restored as eval.py
    restores it, beside the untrained agent (the run's state at step 0)."""
    mp = pytest.MonkeyPatch()
    trainer._cached_trainer.cache_clear()
    mp.setattr(evaluate, 'make_evaluate', _no_physics_evaluate)
    real_save = checkpoint.Checkpoints.save

    def save_then_stop(self, step, state):
        real_save(self, step, state)
        if step == STEPS - CHUNK:
            raise KeyboardInterrupt

    out = {}
    try:
        for name in NAMES:
            run_dir = str(tmp_path_factory.mktemp(name))
            cfg = TrainConfig(agent=name, dataset_dir=tiny_dataset_dir, run_dir=run_dir, **TINY)
            mp.setattr(checkpoint.Checkpoints, 'save', save_then_stop)
            with pytest.raises(KeyboardInterrupt):
                runner.train_run(cfg, log=lambda *_: None)
            mp.setattr(checkpoint.Checkpoints, 'save', real_save)
            summary = runner.train_run(TrainConfig(resume=run_dir, progress=False), log=lambda *_: None)
            _, tr, final, step, keys = restore_run(run_dir)
            ckpt = checkpoint.Checkpoints(os.path.join(run_dir, 'checkpoints'))
            before_last, _ = ckpt.restore(final, STEPS - CHUNK)
            ckpt.close()
            # placed as the runner places it, so the compiled chunk is reused
            _, ds = tr.place(keys, data.load_dataset(os.path.join(tiny_dataset_dir, 'pointmaze-tiny-navigate-v0.npz')))
            again, metrics = tr.run_chunk(before_last, ds)
            out[name] = dict(summary=summary, step=step, final=final, again=again, metrics=jax.device_get(metrics),
                             untrained=tr.init(keys, None), env=tr.env)
    finally:
        mp.undo()
        trainer._cached_trainer.cache_clear()
    return out


@pytest.fixture(scope='module')
def tiny_success(tiny_runs):
    """Success of every trained and untrained agent (seed 0) in one MJX program: the same
    tasks, starts and goals for each (the evaluation key of seed 0 at STEPS)."""
    first = lambda tree: jax.tree.map(lambda x: x[0], tree)  # noqa: E731
    trained = tuple(first(tiny_runs[n]['final'].agent) for n in NAMES)
    untrained = tuple(first(tiny_runs[n]['untrained'].agent) for n in NAMES)
    rows = [_Either(agents=agents, index=jnp.int32(t)) for agents in (trained, untrained) for t in range(len(NAMES))]
    rows = jax.tree.map(lambda *x: jnp.stack(x), *rows)
    run = _mjx_evaluate(tiny_runs[NAMES[0]]['env'], TINY['eval_episodes'])
    keys = jnp.tile(trainer.eval_keys(trainer.seed_keys(TrainConfig(**TINY)), STEPS), (len(rows.index), 1))
    ev = jax.jit(jax.vmap(lambda w, k: run(lambda o, g, kk: w.sample_actions(o, g, kk, 0.0), k)))(rows, keys)
    success, per_task = np.asarray(ev['success']), np.asarray(ev['per_task'])
    n = len(NAMES)
    return {name: dict(trained=success[i], untrained=success[n + i], per_task=per_task[i])
            for i, name in enumerate(NAMES)}


@pytest.mark.slow  # ~3.5 min of 2-core CPU, over CI's budget: python -m pytest -m slow tests/test_qrl.py
def test_tiny_maze_trains_resumes_and_learns(tiny_runs, tiny_success):
    """For each agent: the resumed run ends where an uninterrupted one does; then the
    thresholds (`LEAST`), against 0 for the same agent untrained on the same 50 episodes. The
    tasks need 2-4 cells of travel around the pillar in 100 steps; an untrained actor's mean
    is near 0 (its output layer starts at 1e-2 scale), so it stays put and solves none
    (checked). In our runs at 1200 updates seed 0 reached 72% (qrl), 48% (pi-qrl, whose AWR
    actor learns slowest) and 64% (pi-hiqrl), so each threshold sits near half of that: an
    agent whose value or actor does not learn stays at 0. (One test, not one per agent: under
    pytest-xdist a module fixture runs once per worker that needs it.)"""
    for name in NAMES:
        r, ok = tiny_runs[name], tiny_success[name]
        assert r['step'] == r['summary']['step'] == STEPS, name
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=name),
                     jax.device_get(r['again']), jax.device_get(r['final']))
        assert np.isfinite(r['metrics']['total_loss']).all(), name
        assert ok['untrained'] == 0 and ok['trained'] >= LEAST[name], (name, ok)
