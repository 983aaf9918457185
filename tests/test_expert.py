"""PPO pieces against hand-computed values, PPO learning a toy task, the direction env's
reward, and the shipped ant expert walking where it is told."""

import dataclasses
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from mjx_gcrl.expert import direction, ppo
from mjx_gcrl.expert import policy as expert_policy
from mjx_gcrl.expert import train as expert_train

# --- PPO pieces, by hand ------------------------------------------------------------------


def test_gae_by_hand():
    # discount 0.9, lambda 0.5; step 1 terminates, step 2 is truncated (bootstraps, cuts the trace).
    r = jnp.array([1.0, 2.0, 3.0])
    v = jnp.array([0.5, 0.5, 0.5])
    v_next = jnp.array([0.4, 0.6, 0.7])
    term = jnp.array([0.0, 1.0, 0.0])
    done = jnp.array([0.0, 1.0, 1.0])
    adv, ret = ppo.gae(r, v, v_next, term, done, 0.9, 0.5)
    # deltas: 1 + .9*.4 - .5 = .86;  2 - .5 = 1.5;  3 + .9*.7 - .5 = 3.13
    # A2 = 3.13;  A1 = 1.5 (done cuts);  A0 = .86 + .45 * 1.5 = 1.535
    np.testing.assert_allclose(adv, [1.535, 1.5, 3.13], rtol=1e-6)
    np.testing.assert_allclose(ret, [2.035, 2.0, 3.63], rtol=1e-6)


def test_ppo_terms_by_hand():
    cfg = ppo.PPOConfig(clip_eps=0.2, value_coef=0.5, entropy_coef=0.01)
    total, info = ppo.ppo_terms(new_logp=jnp.log(jnp.array([1.5, 0.5])), old_logp=jnp.zeros(2),
                                adv=jnp.array([3.0, 1.0]),          # normalised -> [1, -1]
                                values=jnp.array([1.0, 2.0]), returns=jnp.array([0.0, 4.0]),
                                entropy=jnp.array([1.0, 3.0]), cfg=cfg)
    # surrogate: min(1.5*1, 1.2*1) = 1.2;  min(0.5*-1, 0.8*-1) = -0.8  -> policy loss -0.2
    # value: 0.5 * mean(1, 4) = 1.25;  entropy 2;  total = -0.2 + 0.625 - 0.02
    np.testing.assert_allclose(info['policy_loss'], -0.2, rtol=1e-6)
    np.testing.assert_allclose(info['value_loss'], 1.25, rtol=1e-6)
    np.testing.assert_allclose(total, 0.405, rtol=1e-6)
    np.testing.assert_allclose(info['approx_kl'], ((0.5 - math.log(1.5)) + (-0.5 - math.log(0.5))) / 2, rtol=1e-5)
    assert float(info['clip_frac']) == 1.0


def test_gaussian_by_hand():
    lp = ppo.gaussian_log_prob(jnp.array([0.5]), jnp.array([0.0]), jnp.array([2.0]))
    np.testing.assert_allclose(lp, -0.5 * 0.25 ** 2 - math.log(2) - 0.5 * math.log(2 * math.pi), rtol=1e-6)
    np.testing.assert_allclose(ppo.gaussian_entropy(jnp.array([2.0, 1.0])),
                               math.log(2) + 1 + math.log(2 * math.pi), rtol=1e-6)
    # log(1 - tanh(u)^2) at u = 0, 1, -30 (saturated: about 2 log 2 - 60, no overflow)
    np.testing.assert_allclose(ppo.tanh_log_det(jnp.array([[0.0], [1.0], [-30.0]])),
                               [0.0, math.log(1 - math.tanh(1.0) ** 2), 2 * math.log(2) - 60], rtol=1e-5)
    # tanh-Gaussian entropy at u = mean + std * eps = 0.5 + 2 * 0.25 = 1
    np.testing.assert_allclose(ppo.tanh_gaussian_entropy(jnp.array([0.5]), jnp.array([2.0]), jnp.array([0.25])),
                               math.log(2) + 0.5 * (1 + math.log(2 * math.pi)) + math.log(1 - math.tanh(1.0) ** 2),
                               rtol=1e-6)


def test_normalizer_matches_numpy():
    rng = np.random.default_rng(0)
    a, b = rng.normal(3, 2, (50, 4)), rng.normal(-1, 0.5, (30, 4))
    n = ppo.Normalizer.create(4).update(jnp.asarray(a)).update(jnp.asarray(b))
    both = np.concatenate([a, b])
    np.testing.assert_allclose(n.mean, both.mean(0), rtol=1e-5)
    np.testing.assert_allclose(n.std, both.std(0), rtol=1e-5)


# --- PPO end to end on a toy task ---------------------------------------------------------


@struct.dataclass
class _ToyState:
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array
    metrics: dict
    key: jax.Array
    t: jax.Array


class _Toy:
    """Observation: a random unit direction; reward = a . d; best mean reward 4/pi ~ 1.27."""

    obs_dim, act_dim = 2, 2

    def reset(self, key):
        k1, k2 = jax.random.split(key)
        z = jnp.zeros(())
        d = direction.random_direction(k1)
        return _ToyState(obs=d, reward=z, terminated=z > 1, truncated=z > 1, final_obs=d, metrics=dict(r=z),
                         key=k2, t=jnp.zeros((), jnp.int32))

    def step(self, s, a):
        k1, k2 = jax.random.split(s.key)
        r = jnp.dot(a, s.obs)
        d = direction.random_direction(k1)
        return _ToyState(obs=d, reward=r, terminated=jnp.zeros((), bool), truncated=(s.t + 1) % 10 == 0,
                         final_obs=d, metrics=dict(r=r), key=k2, t=s.t + 1)


def _toy_ppo():
    return ppo.PPO(_Toy(), ppo.PPOConfig(num_envs=64, unroll_length=8, num_minibatches=4, policy_hidden=(32, 32),
                                         value_hidden=(32, 32)))


def test_ppo_learns_toy_task():
    agent = _toy_ppo()
    ts = agent.init(jax.random.PRNGKey(0))
    ts, first = agent.train_chunk(ts, 5)
    for _ in range(5):
        ts, last = agent.train_chunk(ts, 10)
    assert float(first['reward']) < 0.8 and float(last['reward']) > 1.0, (first['reward'], last['reward'])
    assert int(ts.iteration) == 55


def test_a_runs_first_episodes_end_at_spread_times():
    """PPO starts its envs with the env's first_reset where it has one; the direction task's
    draws each episode's step counter from [0, episode_length), so the first truncations (at
    step episode_length - t) are spread, not one step for every env; later resets start at 0."""
    class Marked(_Toy):
        def first_reset(self, key):
            return self.reset(key).replace(t=jnp.full((), 7, jnp.int32))
    agent = ppo.PPO(Marked(), ppo.PPOConfig(num_envs=8, unroll_length=2, num_minibatches=2, policy_hidden=(8,),
                                            value_hidden=(8,)))
    assert (np.asarray(agent.init(jax.random.PRNGKey(0)).env_state.t) == 7).all()
    env = direction.DirectionEnv(direction.DirectionEnvConfig(episode_length=40))
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    t = np.asarray(jax.jit(jax.vmap(env.first_reset))(keys).t)
    assert t.min() >= 0 and t.max() < 40 and len(set(t.tolist())) > 30, t
    assert (np.asarray(jax.jit(jax.vmap(env.reset))(keys).t) == 0).all()


def test_ppo_ratio_starts_at_one():
    # The rollout's stored log-probs are the loss's log-probs at the same params and statistics.
    agent = _toy_ppo()
    ts = agent.init(jax.random.PRNGKey(1))
    ts = ts.replace(norm=ts.norm.update(jax.random.normal(jax.random.PRNGKey(2), (100, 2))))
    _, traj = agent.rollout(ts.params, ts.norm, ts.env_state, jax.random.PRNGKey(3))
    batch = dict(obs=traj.obs, u=traj.u, log_prob=traj.log_prob, adv=traj.reward, ret=traj.reward)
    _, info = agent.loss(ts.params, ts.norm, jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), batch),
                         jax.random.PRNGKey(4))
    assert abs(float(info['approx_kl'])) < 1e-6 and float(info['clip_frac']) == 0.0


# --- the direction env and the shipped expert ---------------------------------------------
# One compiled program serves every ant check (an ant step costs ~50 s to compile on a CPU):
# 3 scenarios (3, 3 and 6 envs) x 50 steps, computed once per session and shared by xdist workers.

T, EVERY = 50, 25


def _rollouts():
    env = direction.DirectionEnv(direction.DirectionEnvConfig(healthy_reward=0.0, ctrl_cost=0.0, direction_every=EVERY))
    shipped = os.path.isfile(expert_policy.ASSET_PATH)
    if shipped:
        params, mean, std, card = expert_policy.load_expert_file()
        net = ppo.TanhGaussianPolicy(tuple(card['policy_hidden']), direction.ACT_DIM, card['min_std'])
    else:  # an untrained policy: the env checks still run
        net = ppo.TanhGaussianPolicy((8,), direction.ACT_DIM)
        params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, direction.OBS_DIM)))['params']
        mean, std = jnp.zeros(direction.OBS_DIM), jnp.ones(direction.OBS_DIM)

    def run(s, w, acts):
        def body(s, a):
            x = jnp.clip((s.obs - mean) / std, -10, 10)
            nxt = env.step(s, jnp.clip(w * jnp.tanh(net.apply({'params': params}, x)[0]) + a, -1, 1))
            return nxt, dict(xy0=s.data.qpos[:2], xy1=nxt.data.qpos[:2], dir=s.direction, obs=nxt.obs,
                             qpos=nxt.data.qpos, qvel=nxt.data.qvel, reward=nxt.reward,
                             terminated=nxt.terminated, t=nxt.t, next_dir=nxt.direction)
        return jax.lax.scan(body, s, acts)[1]

    keys = jax.random.split(jax.random.PRNGKey(0), 12)
    s = jax.vmap(env.reset)(keys)
    flip = jnp.array([0.0, 1.0, 0.0, 0.0])  # scenario 1: upside down at the start
    qpos = s.data.qpos.at[3:6, 3:7].set(flip)
    s = s.replace(data=s.data.replace(qpos=qpos))
    w = jnp.repeat(jnp.array([0.0, 0.0, 1.0]), jnp.array([3, 3, 6]), total_repeat_length=12)  # 0: random actions; 2: the expert
    acts = jax.random.uniform(jax.random.PRNGKey(1), (12, T, direction.ACT_DIM), minval=-1, maxval=1)
    acts = acts * (jnp.arange(12) < 3)[:, None, None]
    out = jax.jit(jax.vmap(run))(s, w, acts)
    out = {k: np.asarray(v) for k, v in out.items()}
    out['shipped'] = np.array(shipped)
    out['qpos0_z'] = np.array(env.mj_model.qpos0[2])
    return out


@pytest.fixture(scope='module')
def rollouts(tmp_path_factory):
    import fcntl

    # Under xdist the workers' temp dirs share this session's root; without it, basetemp is it.
    root = tmp_path_factory.getbasetemp()
    root = root.parent if os.environ.get('PYTEST_XDIST_WORKER') else root
    path = root / 'expert_rollouts.npz'
    with open(root / 'expert_rollouts.lock', 'w') as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not path.exists():
            np.savez(root / 'expert_rollouts.tmp.npz', **_rollouts())
            os.replace(root / 'expert_rollouts.tmp.npz', path)
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def test_reward_is_velocity_along_direction(rollouts):
    r = {k: v[:3] for k, v in rollouts.items() if v.ndim}  # random actions, 3 envs x T steps
    fd = np.einsum('etk,etk->et', r['xy1'] - r['xy0'], r['dir']) / 0.1
    np.testing.assert_allclose(r['reward'], fd, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(r['obs'][..., -2:], r['next_dir'])
    np.testing.assert_allclose(r['obs'][..., :-2], np.concatenate([r['qpos'][..., 2:], r['qvel']], -1))
    assert np.isfinite(r['obs']).all() and not r['terminated'].any()
    d = r['dir']  # a new direction every EVERY steps, the same one in between
    assert np.allclose(d[:, 0], d[:, EVERY - 1]) and np.allclose(d[:, EVERY], d[:, -1])
    assert not np.allclose(d[:, EVERY - 1], d[:, EVERY])
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-5)


def test_unhealthy_ant_resets(rollouts):
    r = {k: v[3:6] for k, v in rollouts.items() if v.ndim}  # started upside down
    assert r['terminated'][:, 0].all() and (r['t'][:, 0] == 0).all()
    np.testing.assert_allclose(r['qpos'][:, 0, 2], rollouts['qpos0_z'], atol=0.11)
    assert (r['t'][:, -1] == T - 1).all()  # then healthy again (zero actions) until the end


def test_shipped_expert_walks_along_the_direction(rollouts):
    if not rollouts['shipped']:
        pytest.skip(f'{expert_policy.ASSET_PATH} is not trained yet (python -m mjx_gcrl.expert on a GPU)')
    r = {k: v[6:] for k, v in rollouts.items() if v.ndim}  # the expert, deterministic
    assert not r['terminated'].any(), 'the expert fell over'
    along = np.einsum('etk,etk->et', r['xy1'] - r['xy0'], r['dir'])
    speed = along.sum(1) / (T * 0.1)                 # m/s along the commanded directions
    # measured over 24 starts: 0.58-1.78 per env (it has to turn to a new direction at step 25),
    # 1.14 on average; a zero policy moves ~0
    assert (speed > 0.4).all() and speed.mean() > 0.9, speed


def test_expert_file_round_trip(tmp_path):
    net = ppo.TanhGaussianPolicy((16,), direction.ACT_DIM)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, direction.OBS_DIM)))['params']
    norm = ppo.Normalizer.create(direction.OBS_DIM).update(jax.random.normal(jax.random.PRNGKey(1), (10, direction.OBS_DIM)))
    path = str(tmp_path / 'e.npz')
    expert_policy.save_expert(path, params, norm, dict(policy_hidden=[16], min_std=1e-3, normalize_obs=True))
    policy = expert_policy.load_expert(path)
    x = jax.random.normal(jax.random.PRNGKey(2), (5, direction.OBS_DIM))
    want = jnp.tanh(net.apply({'params': params}, norm.apply(x))[0])
    np.testing.assert_allclose(jax.jit(policy)(x[:, :-2], x[:, -2:]), want, rtol=1e-5, atol=1e-6)
    assert os.listdir(tmp_path) == ['e.npz']
    with pytest.raises(FileNotFoundError, match='python -m mjx_gcrl.expert'):
        expert_policy.load_expert(str(tmp_path / 'missing.npz'))


def test_cli_help_lists_every_field(capsys):
    with pytest.raises(SystemExit):
        expert_train.main(['--help'])
    text = capsys.readouterr().out
    for f in ('--out', '--time-budget-s', '--env.direction-every', '--ppo.num-envs', '--ppo.entropy-coef'):
        assert f in text


def test_progress_csv_refuses_another_tasks_columns(tmp_path):
    """A run resumed in the same --out appends under its header; a run of another task (the
    maze fine-tune's extra goals column) is refused, not appended out of line."""
    path = str(tmp_path / 'progress.csv')
    header = expert_train.log_progress(path, dict(iteration=1, speed=0.5), None, echo=False)
    expert_train.log_progress(path, dict(iteration=2, speed=0.6), header, echo=False)
    expert_train.log_progress(path, dict(iteration=3, speed=0.7), None, echo=False)  # a resume
    with open(path) as f:
        assert f.read().splitlines() == ['iteration,speed', '1,0.5', '2,0.6', '3,0.7']
    with pytest.raises(ValueError, match=r'columns of another task \(goals differ\).*another --out'):
        expert_train.log_progress(path, dict(iteration=4, speed=0.7, goals=0.1), None, echo=False)
    with open(path) as f:
        assert len(f.read().splitlines()) == 4


def test_train_writes_atomically_and_resumes(tmp_path):
    # 2 PPO iterations of 2 envs x 2 steps, then a second run with the same --out and 3
    # iterations' steps: it resumes at iteration 2 and runs one more, not three from scratch.
    cfg = expert_train.ExpertTrainConfig(out=str(tmp_path), env_steps=2 * 4, chunk_iterations=1, save_every_s=0.0,
                                   ppo=ppo.PPOConfig(num_envs=2, unroll_length=2, num_minibatches=1, update_epochs=1,
                                                     policy_hidden=(8,), value_hidden=(8,)))
    logs = []
    first = expert_train.train(cfg, log=logs.append)
    assert sorted(os.listdir(tmp_path)) == ['ant_expert.npz', 'ppo_state.msgpack', 'progress.csv']
    card = expert_policy.load_expert_file(str(tmp_path / 'ant_expert.npz'))[3]
    assert card['policy_hidden'] == [8] and card['env']['direction_every'] == 100
    assert (card['env_steps'], card['iteration']) == (8, 2)
    again = expert_train.train(dataclasses.replace(cfg, env_steps=3 * 4), log=logs.append)
    assert any(s.startswith('resumed from') and s.endswith('at iteration 2') for s in logs)
    rows = (tmp_path / 'progress.csv').read_text().splitlines()
    assert [int(r.split(',')[0]) for r in rows[1:]] == [1, 2, 3]
    assert expert_policy.load_expert_file(str(tmp_path / 'ant_expert.npz'))[3]['iteration'] == 3
    assert np.isfinite(first['policy_loss']) and np.isfinite(again['value_loss'])


def test_maze_finetune_runs_from_the_shipped_policy_and_resumes(tmp_path):
    """The C-engine maze fine-tuner: starts from a policy file alone, writes a loadable
    expert with its fine-tune card, and a second run continues from its own state."""
    if not os.path.isfile(expert_policy.ASSET_PATH):
        pytest.skip('no shipped ant expert')
    from mjx_gcrl.expert import maze_finetune

    cfg = maze_finetune.MazeFinetuneConfig(init=os.path.dirname(expert_policy.ASSET_PATH), out=str(tmp_path), mazes=('tiny',),
                                         num_envs=4, unroll_length=8, num_minibatches=2, update_epochs=1,
                                         iterations=2, save_every_s=1e9)
    logs = []
    m = maze_finetune.finetune(cfg, log=logs.append)
    assert 'fresh value net' in logs[0] and np.isfinite(m['policy_loss']) and m['env/speed'] > 0.0
    _, _, _, card = expert_policy.load_expert_file(str(tmp_path / 'ant_expert.npz'))
    assert card['finetune']['iterations'] == 2 and card['finetune']['env_steps'] == 64
    policy = expert_policy.load_expert(str(tmp_path / 'ant_expert.npz'))
    assert policy(jnp.zeros(27), jnp.array([1.0, 0.0])).shape == (8,)
    logs.clear()
    maze_finetune.finetune(dataclasses.replace(cfg, iterations=1), log=logs.append)
    assert logs[0].startswith('continuing') and 'ppo_state.msgpack' in logs[0]
    rows = open(tmp_path / 'progress.csv').read().strip().splitlines()
    assert len(rows) == 1 + 3  # header + 2 + 1 iterations


def test_c_maze_rewards_speed_along_the_direction():
    from mjx_gcrl.expert import maze_finetune

    env = maze_finetune.CMazes(('tiny',), 2, 1000, direction.DirectionEnvConfig(), np.random.default_rng(0))
    d = env.directions()
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-4)
    xy0 = np.stack([x.qpos[:2].copy() for x in env.data])
    reward, term, trunc, speed, _ = env.step(np.zeros((2, 8)), d)
    xy1 = np.stack([x.qpos[:2] for x in env.data])
    np.testing.assert_allclose(speed, np.sum((xy1 - xy0) * d, 1) / env.dt, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(reward, speed + 1.0 * (term == 0), rtol=1e-6, atol=1e-9)  # zero action: no ctrl cost
    assert env.obs(d).shape == (2, 29)
