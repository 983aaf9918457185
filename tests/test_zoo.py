"""GCBC, GCIQL, Pi-GCIQL, CRL: losses against numpy, updates, presets, and the tiny maze end to end."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl import config
from mjx_gcrl.agents import AGENTS, agent_config, common, crl, make_agent
from mjx_gcrl.config import TrainConfig

OBS, ACT, B = 4, 2, 16
NEW = ('gcbc', 'gciql', 'pi-gciql', 'crl')


def tiny(name, **kw):
    """Small nets for unit tests (GCBC has no value net; CRL's latent shrinks too)."""
    kw.setdefault('actor_hidden_dims', (16,))
    if name != 'gcbc':
        kw.setdefault('value_hidden_dims', (16,))
    if name == 'crl':
        kw.setdefault('latent_dim', 8)
    return agent_config(name, **kw)


def make_batch(key, b=B):
    ks = jax.random.split(key, 6)
    obs = jax.random.normal(ks[0], (b, OBS))
    at_goal = jnp.arange(b) % 4 == 0
    goals = jnp.where(at_goal[:, None], obs, jax.random.normal(ks[1], (b, OBS)))
    return {'observations': obs, 'next_observations': obs + 0.1 * jax.random.normal(ks[2], (b, OBS)),
            'actions': jnp.tanh(jax.random.normal(ks[3], (b, ACT))), 'value_goals': goals,
            'rewards': jnp.where(at_goal, 0.0, -1.0), 'masks': jnp.where(at_goal, 0.0, 1.0),
            'actor_goals': jax.random.normal(ks[4], (b, OBS))}


def np_log_normal(x, mean):
    return np.sum(-0.5 * (x - mean) ** 2 - 0.5 * np.log(2 * np.pi), -1)


def np_expectile(diff, tau):
    return np.where(diff >= 0, tau, 1 - tau) * diff ** 2


def _last_dense(tree):
    return max((k for k in tree if k.startswith('Dense')), key=lambda k: int(k.split('_')[1]))


def constant_heads(value_params, c):
    """A GCValue's heads with their last layer zeroed and biases c: V_h = c_h everywhere."""
    heads = dict(value_params['heads'])
    last = _last_dense(heads)
    heads[last] = {'kernel': jnp.zeros_like(heads[last]['kernel']), 'bias': jnp.array(c, jnp.float32)[:, None]}
    return {**value_params, 'heads': heads}


def constant_actor(actor_params, mean):
    """A GCActor whose mean is `mean` for every input."""
    actor = dict(actor_params)
    last = _last_dense(actor)
    actor[last] = {'kernel': jnp.zeros_like(actor[last]['kernel']), 'bias': jnp.array(mean, jnp.float32)}
    return actor


def create(name, key=0, **kw):
    cfg = tiny(name, **kw)
    return jax.jit(lambda k: make_agent(name, k, OBS, ACT, cfg))(jax.random.PRNGKey(key))


# ----------------------------------------------------------------------------------------
# Array-level losses.


def test_ddpgbc_loss_normalises_q_by_its_mean_abs_without_gradient():
    q = np.array([-2.0, -4.0, 1.0, -3.0], np.float32)
    logp = np.array([-1.0, -2.5, -0.5, -3.0], np.float32)
    alpha = 0.3
    loss, info = common.ddpgbc_loss(jnp.array(q), jnp.array(logp), alpha)
    norm = np.abs(q).mean() + 1e-6
    np.testing.assert_allclose(info['q_loss'], -q.mean() / norm, rtol=1e-6)
    np.testing.assert_allclose(info['bc_loss'], -alpha * logp.mean(), rtol=1e-6)
    np.testing.assert_allclose(loss, -q.mean() / norm - alpha * logp.mean(), rtol=1e-6)
    # The normaliser carries no gradient: dL/dq_b = -1 / (B * mean|q|), the same for every b
    # (through the normaliser it would be -1/(B norm) + mean(q) sign(q_b) / (B norm^2)).
    gq, glp = jax.grad(lambda a, b: common.ddpgbc_loss(a, b, alpha)[0], argnums=(0, 1))(jnp.array(q), jnp.array(logp))
    np.testing.assert_allclose(gq, np.full(4, -1.0 / (4 * norm)), rtol=1e-5)
    np.testing.assert_allclose(glp, np.full(4, -alpha / 4), rtol=1e-6)
    # scale-free Q term: the same q_loss for values 100 times larger
    np.testing.assert_allclose(common.ddpgbc_loss(jnp.array(100 * q), jnp.array(logp), alpha)[1]['q_loss'],
                               info['q_loss'], rtol=1e-5)


def _np_bce(x, y):
    return -(y * np.log(1 / (1 + np.exp(-x))) + (1 - y) * np.log(1 - 1 / (1 + np.exp(-x))))


def test_contrastive_loss_against_numpy():
    """Binary NCE over the batch: logits[i, j, h] = phi_h,i . psi_h,j / sqrt(D), positives on
    the diagonal (row i's own goal), every logit a sigmoid cross-entropy, mean over i, j, h."""
    rng = np.random.default_rng(0)
    h, b, d = 2, 5, 3
    phi, psi = rng.normal(size=(h, b, d)).astype(np.float32), rng.normal(size=(h, b, d)).astype(np.float32)
    loss, info = crl.contrastive_loss(jnp.array(phi), jnp.array(psi))
    logits = np.stack([phi[e] @ psi[e].T for e in range(h)], -1) / np.sqrt(d)  # [i, j, h]
    want = np.mean(_np_bce(logits, np.eye(b)[:, :, None]))
    np.testing.assert_allclose(loss, want, rtol=1e-5)
    mean = logits.mean(-1)
    # the diagonal holds Q of each row's own (s, a, g): the critic's value on the batch
    np.testing.assert_allclose(np.diag(mean), np.asarray(crl.bilinear(jnp.array(phi), jnp.array(psi))).mean(0),
                               rtol=1e-5)
    np.testing.assert_allclose(info['logits_pos'], np.diag(mean).mean(), rtol=1e-5)
    np.testing.assert_allclose(info['logits_neg'], mean[~np.eye(b, dtype=bool)].mean(), rtol=1e-5)
    np.testing.assert_allclose(info['categorical_accuracy'], np.mean(mean.argmax(1) == np.arange(b)))
    # each row's own goal is its positive: one-hot embeddings matched row by row give a small
    # loss and pick every row's own goal; the same goals shifted by one row give a large one
    match = jnp.broadcast_to(4.0 * jnp.eye(b, d + 2), (h, b, d + 2))
    aligned, ainfo = crl.contrastive_loss(match, match)
    shifted, sinfo = crl.contrastive_loss(match, jnp.roll(match, 1, axis=1))
    assert float(aligned) < 0.6 < 1.5 < float(shifted), (float(aligned), float(shifted))  # off the diagonal: log 2
    assert float(ainfo['categorical_accuracy']) == 1.0 and float(sinfo['categorical_accuracy']) == 0.0


# ----------------------------------------------------------------------------------------
# The agents' losses with hand-set networks.


def test_gcbc_loss_is_the_log_likelihood_of_the_data_actions():
    agent = create('gcbc')
    batch = make_batch(jax.random.PRNGKey(1))
    mean = np.array([0.4, -0.7], np.float32)
    set_mean = agent.replace(params={'actor': constant_actor(agent.params['actor'], mean)})
    loss, info = jax.jit(lambda a, b: a.actor_loss(b, a.params))(set_mean, batch)
    np.testing.assert_allclose(loss, -np.mean(np_log_normal(np.asarray(batch['actions']), mean)), rtol=1e-5)
    # the actor reads the actor goals, not the value goals
    loss_fn = jax.jit(lambda a, b: a.actor_loss(b, a.params)[0])
    base = float(loss_fn(agent, batch))
    assert float(loss_fn(agent, {**batch, 'value_goals': -batch['value_goals']})) == base
    assert float(loss_fn(agent, {**batch, 'actor_goals': -batch['actor_goals']})) != base


def test_gciql_losses_with_hand_set_networks():
    """V = v (-2, below the target Q; 0, above it), Q = (-1.5, -0.5) online, (-1, -3) target,
    actor mean (1.7, -0.2): V's expectile regression to min_h Q_target (weight 0.9 where Q > V,
    0.1 where below), Q's squared error to r + 0.99 m V(s') summed over heads, the DDPG+BC
    actor at the actor's clipped mode."""
    agent = create('gciql', alpha=0.3)
    batch = make_batch(jax.random.PRNGKey(2))

    @jax.jit
    def losses(agent, v_const):
        p = agent.params
        params = {'value': constant_heads(p['value'], v_const[None]), 'critic': constant_heads(p['critic'], [-1.5, -0.5]),
                  'target_critic': constant_heads(p['target_critic'], [-1.0, -3.0]),
                  'actor': constant_actor(p['actor'], [1.7, -0.2])}
        a = agent.replace(params=params)
        return a.value_loss(batch, a.params)[0], a.critic_loss(batch, a.params)[0], a.actor_loss(batch, a.params)

    r, m = np.asarray(batch['rewards']), np.asarray(batch['masks'])
    bc = -0.3 * np.mean(np_log_normal(np.asarray(batch['actions']), np.array([1.7, -0.2])))
    for v_const in (-2.0, 0.0):
        v_loss, c_loss, (a_loss, a_info) = losses(agent, jnp.float32(v_const))
        np.testing.assert_allclose(v_loss, np_expectile(np.float32(-3.0 - v_const), 0.9), rtol=1e-5)
        target = r + 0.99 * m * v_const
        np.testing.assert_allclose(c_loss, np.mean((-1.5 - target) ** 2) + np.mean((-0.5 - target) ** 2), rtol=1e-5)
        # Q = min(-1.5, -0.5) everywhere: q_loss = 1.5 / 1.5; behaviour cloning at the unclipped mean
        np.testing.assert_allclose(a_info['q_loss'], 1.0, rtol=1e-5)
        np.testing.assert_allclose(a_loss, 1.0 + bc, rtol=1e-5)


def test_ddpgbc_actors_read_the_critic_at_their_clipped_mode_and_train_only_the_actor():
    """GCIQL's and CRL's actor loss: Q at (s, actor goal, clip(mode)), min over heads,
    normalised; gradients reach the actor only (the critic is held fixed)."""
    batch = make_batch(jax.random.PRNGKey(3))
    mode = jnp.broadcast_to(jnp.array([1.0, -0.2]), (B, ACT))  # the actor's mean (1.7, -0.2), clipped
    bc = -0.1 * np.mean(np_log_normal(np.asarray(batch['actions']), np.array([1.7, -0.2])))

    def run(agent):
        agent = agent.replace(params={**agent.params, 'actor': constant_actor(agent.params['actor'], [1.7, -0.2])})
        c, ag = agent.params['critic'], batch['actor_goals']
        q = (agent._critic(c, batch['observations'], ag, mode) if hasattr(agent, '_critic')
             else crl.bilinear(*agent._embed(c, batch['observations'], mode, ag)))
        loss = agent.actor_loss(batch, agent.params)[0]
        grads = jax.grad(lambda p: agent.actor_loss(batch, p)[0])(common.trainable(agent.params))
        return q, loss, {k: jnp.max(jnp.stack([jnp.abs(x).max() for x in jax.tree.leaves(v)]))
                         for k, v in grads.items()}

    for name in ('gciql', 'crl'):
        q, loss, grads = jax.device_get(jax.jit(run)(create(name, key=4, alpha=0.1)))
        q = q.min(0)
        assert q.shape == (B,) and np.ptp(q) > 0
        np.testing.assert_allclose(loss, -q.mean() / (np.abs(q).mean() + 1e-6) + bc, rtol=1e-4, err_msg=name)
        for key, size in grads.items():
            assert (size > 0) == (key == 'actor'), (name, key, size)


# ----------------------------------------------------------------------------------------
# Updates.


@pytest.mark.parametrize('name', NEW)
def test_update_decreases_its_loss_on_a_fixed_batch(name):
    """60 updates on one batch lower each trained loss of the agent by a tenth or more (GCIQL's
    target net moves slowly meanwhile); GCIQL's target net moves by tau from the critic of
    before the update. One compiled program per agent."""
    cfg = tiny(name)
    batch = make_batch(jax.random.PRNGKey(6))
    key = jax.random.PRNGKey(7)

    @jax.jit
    def fit(k):
        agent = make_agent(name, k, OBS, ACT, cfg)
        losses = lambda a: a.total_loss(batch, common.trainable(a.params), key)[1]  # noqa: E731
        trained = jax.lax.fori_loop(0, 60, lambda _, x: x.update(batch)[0], agent)
        return losses(agent), losses(trained), trained.params, trained.update(batch)[0].params

    before, after, cur, nxt = jax.device_get(fit(jax.random.PRNGKey(5)))
    # GCBC's loss has a floor, -log N(a; a, I) = log(2 pi) for 2-d actions: its excess falls
    floor = {'actor/loss': math.log(2 * math.pi)} if name == 'gcbc' else {}
    main = {'gcbc': ['actor/loss'], 'gciql': ['value/loss', 'critic/loss', 'total_loss'],
            'pi-gciql': ['critic/loss', 'eikonal/loss', 'total_loss'], 'crl': ['critic/loss']}[name]
    for k in main:
        b, a = float(before[k]) - floor.get(k, 0), float(after[k]) - floor.get(k, 0)
        assert 0 <= a < 0.9 * b, (k, b, a)
    if name.endswith('gciql'):
        jax.tree.map(lambda o, t, n: np.testing.assert_allclose(n, t + 0.005 * (o - t), rtol=1e-6, atol=1e-8),
                     cur['critic'], cur['target_critic'], nxt['target_critic'])


def test_gciql_frozen_passes_as_fused_kernels():
    """GCIQL's passes without gradient, the target Q on concat(s, g, a) (two heads) and
    V(s', g) (one head), run as the fused kernels (here in Pallas' interpreter) give XLA's
    values. (On one GPU in bfloat16, frozen_kernel='auto' picks the kernels.)"""
    from mjx_gcrl.agents import fused
    agent = create('gciql', key=8)
    b = make_batch(jax.random.PRNGKey(9))
    ga = jnp.concatenate([b['value_goals'], b['actions']], -1)

    @jax.jit
    def both(agent):
        out = {}
        for mode in ('xla', 'interpret'):
            out[mode] = (fused.FrozenValue(agent.nets.critic, mode)(agent.params['target_critic'], b['observations'], ga),
                         fused.FrozenValue(agent.nets.value, mode)(agent.params['value'], b['next_observations'],
                                                                   b['value_goals']))
        return out
    out = jax.device_get(both(agent))
    assert out['xla'][0].shape == (2, B) and out['xla'][1].shape == (1, B)
    jax.tree.map(lambda a, c: np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-6), out['xla'], out['interpret'])


# ----------------------------------------------------------------------------------------
# Registry and presets.


def test_registry_and_presets():
    assert set(NEW) <= set(AGENTS)
    assert AGENTS['gciql'][1].expectile == 0.9 and not AGENTS['gciql'][1].eikonal.enabled
    eik = AGENTS['pi-gciql'][1].eikonal
    assert eik.weight == 1.0 and eik.speed == 'constant'
    assert AGENTS['crl'][1].latent_dim == 512

    def presets(env, agent):
        return config.presets(TrainConfig(env=env, agent=agent))

    want = {('gciql', 'pointmaze-medium-navigate'): 0.003, ('gciql', 'antmaze-large-navigate'): 0.3,
            ('gciql', 'antmaze-medium-explore'): 0.01, ('pi-gciql', 'pointmaze-large-stitch'): 0.003,
            ('crl', 'pointmaze-medium-navigate'): 0.03, ('crl', 'antmaze-large-stitch'): 0.1,
            ('crl', 'antmaze-large-explore'): 0.003}
    for (agent, env), alpha in want.items():
        assert presets(env, agent)[0].alpha == alpha, (agent, env)
    a, s = presets('pointmaze-giant-navigate', 'gciql')
    assert a.discount == 0.995 and s.discount == 0.995
    a, s = presets('pointmaze-medium-stitch', 'crl')
    assert (s.value_p_curgoal, s.value_p_trajgoal, s.value_p_randomgoal, s.value_geom_sample) == (0, 1, 0, True)
    assert (s.actor_p_trajgoal, s.actor_p_randomgoal) == (0.5, 0.5)
    a, s = presets('pointmaze-medium-stitch', 'gciql')
    assert (s.value_p_curgoal, s.value_p_trajgoal, s.value_p_randomgoal) == (0.2, 0.5, 0.3)
    for env in ('pointmaze-medium-stitch', 'antmaze-large-explore'):  # OGBench's GCBC: trajectory goals everywhere
        assert (presets(env, 'gcbc')[1].actor_p_trajgoal, presets(env, 'gcbc')[1].actor_p_randomgoal) == (1.0, 0.0)
    a, _ = config.presets(TrainConfig(env='pointmaze-tiny-navigate', agent='gcbc', hidden_dims=(8,)))
    assert a.actor_hidden_dims == (8,) and not hasattr(a, 'value_hidden_dims')
    with pytest.raises(ValueError, match="agent 'crl' has no Eikonal term.*pi-gciql"):
        config.check(TrainConfig(agent='crl', eikonal_weight=1.0))
    with pytest.raises(ValueError, match="agent 'gcbc' has no value-net pass.*auto or xla"):
        config.check(TrainConfig(agent='gcbc', frozen_kernel='interpret'))
    with pytest.raises(ValueError, match='unknown agent .*' + '.*'.join(sorted(AGENTS))):
        config.check(TrainConfig(agent='iql'))
    with pytest.raises(ValueError, match='has no field'):
        agent_config('gcbc', value_hidden_dims=(8,))
    assert math.isclose(dataclasses.replace(AGENTS['crl'][1], alpha=0.03).alpha, 0.03)


# ----------------------------------------------------------------------------------------
# The GPU benches, at a tiny size on the CPU.


def test_bench_train_rows_for_the_new_agents(tiny_dataset_dir, monkeypatch, tmp_path):
    """bench_train's table: one seed-updates/s row per agent and config, agents without V
    (GCBC, CRL) print '-' for the value loss. (test_train's small_cfg sizes: its resume test
    compiles the same training chunks.)"""
    import json
    import sys

    from bench import bench_train
    monkeypatch.setenv('OUT', str(tmp_path))
    monkeypatch.setattr(sys, 'argv', ['bench_train.py', '--env', 'pointmaze-tiny-navigate', '--agents', 'gcbc', 'crl',
                                      '--chunk', '20', '--host-updates', '0', '--configs', 'float32:2',
                                      '--hidden-dims', '64', '64', '--batch-size', '256', '--dataset-dir', tiny_dataset_dir])
    bench_train.main()
    res = json.load(open(tmp_path / 'bench_train.json'))
    rows = {r[0]: r for r in res['rows']}
    assert set(rows) == {'gcbc', 'crl'} and res['header'][5] == 'seed-updates/s'
    for r in rows.values():
        assert r[3] == 2 and float(r[5].replace(',', '')) > 0 and r[7] == '-' and np.isfinite(float(r[8]))


def test_learning_check_table(tiny_dataset_dir, monkeypatch, tmp_path):
    """learning_check: each agent trained and evaluated in one program (here with an
    evaluator without physics), its row beside the published figure, labelled by source."""
    import json

    from bench import learning_check
    from mjx_gcrl import evaluate

    def make_evaluate(env, num_episodes, episode_length=None, mesh=None):
        def run(policy, key):  # per task: 0.5 + 0.5 tanh(a . u) at the task's start
            a = jax.vmap(policy)(env.task_init, env.task_goal, jax.random.split(key, env.num_tasks))
            u = env.task_goal - env.task_init
            per_task = 0.5 + 0.5 * jnp.tanh(jnp.sum(a * u, -1))
            return dict(success=per_task.mean(), per_task=per_task, steps=jnp.zeros(env.num_tasks))
        return run

    monkeypatch.setattr(evaluate, 'make_evaluate', make_evaluate)
    monkeypatch.setenv('OUT', str(tmp_path))
    res = learning_check.main(['--env', 'pointmaze-tiny-navigate', '--agents', 'gcbc', '--seeds', '2',
                               '--train-steps', '4', '--eval-episodes', '1', '--hidden-dims', '8', '--batch-size',
                               '16', '--dataset-dir', tiny_dataset_dir, '--gpus'])
    assert res['gcbc']['updates'] == 4 and np.asarray(res['gcbc']['per_task']).shape == (2, 5)
    table = json.load(open(tmp_path / 'learning_check.json'))
    assert [r[0] for r in table['rows']] == ['gcbc'] and table['rows'][0][5] == '-'  # nothing published on tiny
    ns = type('A', (), dict(env='pointmaze-medium-navigate', seeds=2))
    row = learning_check._row(ns, dict(agent='gciql', updates=10, per_task=[[1, 0, 1, 0, 1], [0] * 5],
                                       compile_s=1.0, run_s=2.0))
    assert row[2] == '30.0 +- 30.0' and row[5] == '53 (OGBench)' and row[8] == '10'
    assert learning_check._row(ns, dict(agent='pi-hiql', updates=1, per_task=[[0] * 5], compile_s=0,
                                        run_s=1))[5] == '93 (Eikonal paper)'
    assert learning_check.worker_args(['--agents', 'a', 'b', '--seeds', '4', '--gpus', '1', '2', '--dtype=bfloat16',
                                       '--out-name=x.md']) == ['--seeds', '4', '--dtype=bfloat16']
    with pytest.raises(SystemExit, match='unknown agent'):
        learning_check.main(['--agents', 'sac', '--gpus'])


# ----------------------------------------------------------------------------------------
# Learning on the tiny maze, without a rollout.

ORACLE_BARS = {'gcbc': (1000, 0.5), 'crl': (1000, 0.25), 'pi-gciql': (3000, 0.3),
               'qrl': (1000, 0.3), 'pi-qrl': (1000, 0.35), 'pi-hiqrl': (1000, 0.35)}
"""(updates, least mean cosine) of the agents without a success bar in CI: on the tiny maze
their success at CI-sized updates (16%, 16%, 22% on one draw of the data, GCBC 4% on another)
sits too near the untrained 0% for a bar. Measured on two collections of the tiny dataset,
seed 0, 512 pairs: GCBC 0.66 / 0.76 at 1000 updates, CRL 0.41 / 0.47 at 1000, Pi-GCIQL 0.38
at 3000 and 0.20 after one update (GCIQL, whose success bar is in test_train, 0.44 at 3000);
untrained 0.24-0.25, -0.13 to -0.15 and 0.22. The quasimetric agents (latent 64), whose
tiny-maze success run is marked slow: QRL 0.51, Pi-QRL 0.64, Pi-HiQRL 0.62 at 1000 updates,
untrained -0.15, -0.15, -0.05."""


@pytest.mark.parametrize('name', sorted(ORACLE_BARS))
def test_trained_actor_follows_the_bfs_oracle(name, tiny_dataset_dir):
    """The tiny dataset's actions are the BFS oracle's direction plus noise, so an actor that
    learns from it points where the oracle does: the mean cosine between its deterministic
    action and the oracle's direction from a dataset state towards another dataset state's
    cell (pairs drawn at random, where the oracle moves) rises above the untrained actor's,
    to the bar of `ORACLE_BARS`."""
    import os

    from mjx_gcrl import data
    from mjx_gcrl.env import mazes
    from mjx_gcrl.trainer import Trainer, seed_keys

    updates, least = ORACLE_BARS[name]
    ds = data.load_dataset(os.path.join(tiny_dataset_dir, 'pointmaze-tiny-navigate-v0.npz'))
    cfg = TrainConfig(env='pointmaze-tiny-navigate', agent=name, seeds=1, batch_size=256, hidden_dims=(64, 64),
                      train_steps=updates, eval_interval=updates, log_interval=updates, progress=False,
                      dataset_dir=tiny_dataset_dir, latent_dim=64 if name.endswith('qrl') else None)
    tr = Trainer(cfg)
    start = tr.init(seed_keys(cfg), None)
    end, metrics = tr.run_chunk(start, ds)
    assert int(np.sum(metrics['nonfinite'])) == 0
    rng = np.random.default_rng(0)
    obs = ds.observations[rng.integers(0, ds.size, 512)]
    goals = ds.observations[rng.integers(0, ds.size, 512)]
    t = tr.env.tables

    def direction(p, g):
        sub = mazes.oracle_subgoal(t, p, mazes.cell_of(t, g))
        return (sub - p) / (jnp.linalg.norm(sub - p) + 1e-6)
    d = jax.vmap(direction)(obs[:, :2], goals[:, :2])
    moving = np.asarray(jnp.linalg.norm(d, axis=-1) > 0.5)

    def cosine(agent):
        a = jax.tree.map(lambda x: x[0], agent).sample_actions(obs, goals, jax.random.PRNGKey(0), temperature=0.0)
        c = jnp.sum(a * d, -1) / (jnp.linalg.norm(a, axis=-1) * jnp.linalg.norm(d, axis=-1) + 1e-9)
        return float(np.asarray(c)[moving].mean())
    before, after = cosine(start.agent), cosine(end.agent)
    assert after >= least and after >= before + 0.1, (name, before, after)
