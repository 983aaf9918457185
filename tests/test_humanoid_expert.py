"""The humanoid's expert: its reward against dm_control's tolerance by hand and against the
pace of the evaluation tasks, the open-floor direction task's starts and steps, the maze
fine-tune's oracle commands, a PPO run written / resumed / loaded, the refusal to collect
without a policy file, a tiny humanoidmaze dataset collected with the trained file, loaded by
ogbench and trained on, and the shipped expert: loaded as the collector's, and its walk.

One small env (a 4-state lying pool) serves the env checks; the PPO run is 4 envs x 4 steps."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl.expert import humanoid as hx
from mjx_gcrl.expert import policy as expert_policy
from mjx_gcrl.expert.ppo import PPOConfig

TINY = hx.HumanoidDirectionConfig(reset_pool=4, direction_every=3, episode_length=5, standing_frac=0.5)


def test_tolerance_by_hand():
    x = jnp.array([2.0, 1.0, 0.5, 0.0, -1.0])
    # inside [1, 3] -> 1; one margin (0.5) below -> value_at_margin; two below -> gaussian 0.1^4
    np.testing.assert_allclose(hx.tolerance(x, 1.0, 3.0, 0.5), [1.0, 1.0, 0.1, 0.1 ** 4, 0.1 ** 16], rtol=1e-5)
    np.testing.assert_allclose(hx.tolerance(x, 1.0, 3.0, 2.0, 'linear', 0.0), [1.0, 1.0, 0.75, 0.5, 0.0], rtol=1e-6)
    np.testing.assert_allclose(hx.tolerance(x, 0.0, 0.0, 1.0, 'quadratic', 0.0), [0.0, 0.0, 0.75, 1.0, 0.0], rtol=1e-6)
    with pytest.raises(ValueError, match='unknown sigmoid'):
        hx.tolerance(x, 0.0, 1.0, 1.0, 'cubic')


def test_walk_reward_by_hand():
    cfg = hx.HumanoidDirectionConfig(target_speed=1.5)
    a = jnp.zeros(21).at[0].set(0.5)  # control tolerance mean: (20 + 0.75) / 21
    r, terms = hx.walk_reward(jnp.float32(1.5), jnp.float32(1.0), a, jnp.float32(0.75), cfg)
    control = (4 + 20.75 / 21) / 5
    np.testing.assert_allclose(terms['move'], (5 * 0.5 + 1) / 6, rtol=1e-6)
    np.testing.assert_allclose(r, control * (5 * 0.5 + 1) / 6, rtol=1e-6)
    # lying (head at 0.3, 1.1 below 1.4 of a linear margin of 1.4; torso on its side, up_z 0):
    # small but not 0, and rising with the head, so getting up pays from the floor on
    r_lying, t = hx.walk_reward(jnp.float32(0.3), jnp.float32(0.0), jnp.zeros(21), jnp.float32(0.0), cfg)
    np.testing.assert_allclose(t['standing'], 1 - 1.1 / 1.4, rtol=1e-5)
    np.testing.assert_allclose(t['upright'], 1 - 0.9 / 1.9, rtol=1e-6)
    np.testing.assert_allclose(r_lying, (1 - 1.1 / 1.4) * (1 - 0.9 / 1.9) / 6, rtol=1e-5)
    r_kneel, _ = hx.walk_reward(jnp.float32(0.9), jnp.float32(0.0), jnp.zeros(21), jnp.float32(0.0), cfg)
    assert 0 < float(r_lying) < float(r_kneel) < 1 / 6
    # on the floor at any speed: less than standing still
    r_slide, _ = hx.walk_reward(jnp.float32(0.3), jnp.float32(0.0), jnp.zeros(21), jnp.float32(3.0), cfg)
    assert float(r_slide) < 1 / 6
    # walking backwards at full speed earns the standing still reward, no more
    r_back, _ = hx.walk_reward(jnp.float32(1.5), jnp.float32(1.0), jnp.zeros(21), jnp.float32(-1.5), cfg)
    np.testing.assert_allclose(r_back, 1 / 6, rtol=1e-6)
    # lunging along the command, the head between the floor and ~1.2 m (a diving gait that falls
    # every ~50 steps: a head of 0.7, the torso tilted, 0.8 m/s) earns less than standing still,
    # and walking upright at a third of the target speed more
    r_lunge, _ = hx.walk_reward(jnp.float32(0.7), jnp.float32(0.8), jnp.zeros(21), jnp.float32(0.8), cfg)
    r_walk, _ = hx.walk_reward(jnp.float32(1.5), jnp.float32(1.0), jnp.zeros(21), jnp.float32(0.5), cfg)
    assert float(r_lunge) < 1 / 6 < float(r_walk), (float(r_lunge), float(r_walk))
    # the move term counts by the head's height on dm_control's gaussian margin (0.35, 0.1 there)
    _, t_low = hx.walk_reward(jnp.float32(1.05), jnp.float32(1.0), jnp.zeros(21), jnp.float32(1.5), cfg)
    np.testing.assert_allclose(t_low['move'], (5 * 0.1 + 1) / 6, rtol=1e-5)


def test_default_target_speed_pays_the_pace_the_longest_tasks_need():
    """The move term is full from target_speed on, so a policy gains nothing from walking
    faster. Each evaluation task of medium and large has to be walked, cell centre to cell
    centre along the BFS path, within its episode (2,000 steps of 0.025 s): large's longest
    (19 cells, 76 m) needs 1.52 m/s on average, more than the 1.5 m/s this default once was."""
    from mjx_gcrl.env import mazes
    from mjx_gcrl.env.humanoid import HumanoidMazeEnv, build_humanoid_spec

    target = hx.HumanoidDirectionConfig().target_speed
    dt = HumanoidMazeEnv.frame_skip * float(build_humanoid_spec(None).compile().opt.timestep)
    for name in ('medium', 'large'):
        maze = mazes.load_maze(name)
        seconds = HumanoidMazeEnv.default_episode_length(maze) * dt
        for start, goal in maze.tasks:
            cells = int(maze.dist[maze.cell_index[tuple(start)], maze.cell_index[tuple(goal)]])
            assert cells * mazes.MAZE_UNIT / seconds < target, (name, start, goal, cells)


def test_a_fall_is_the_head_dropping_to_the_floor_not_a_stride():
    """falls: the head dropping through fall_height (0.5 m), once; a stride that dips the head
    from 1.4 to 0.7 m is not one, nor lying still or getting up."""
    import types

    def falls(head_before, head_after):
        me = types.SimpleNamespace(cfg=hx.HumanoidDirectionConfig(), dt=0.025)
        ob = lambda h: jnp.zeros(67).at[hx.HEAD_Z].set(h).at[hx.UP_Z].set(1.0)  # noqa: E731
        rest = types.SimpleNamespace(qpos=jnp.zeros(28))
        s = types.SimpleNamespace(obs=jnp.concatenate([ob(head_before), jnp.array([1.0, 0.0])]), data=rest,
                                  direction=jnp.array([1.0, 0.0]))
        _, terminated, m = hx.HumanoidDirectionEnv.reward(me, s, rest, ob(head_after), jnp.zeros(21))
        assert not bool(terminated)  # a fallen humanoid gets up, as in the maze
        return float(m['falls'])

    assert falls(0.6, 0.4) == 1.0 and falls(0.5, 0.49) == 1.0
    assert falls(1.2, 0.7) == 0.0  # a stride's dip
    assert falls(0.3, 0.2) == 0.0 and falls(0.4, 0.6) == 0.0 and falls(0.4, 0.3) == 0.0  # lying, getting up


@pytest.fixture(scope='module')
def env():
    return hx.HumanoidDirectionEnv(TINY, pool_batch=4)


@pytest.mark.slow  # its reset and step programs compile for about 2 minutes on a CPU (CI's time limit)
def test_starts_lying_or_upright_and_steps(env):
    # the lying pool is the maze reset: after 40 random actions every humanoid is on the floor
    heads = jax.vmap(lambda q, v: env.get_obs(env._data0.replace(qpos=q, qvel=v), jnp.zeros(2)))(
        env.pool_qpos, env.pool_qvel)[:, hx.HEAD_Z]
    assert heads.shape == (4,) and float(heads.max()) < 1.0, heads
    n = 16
    reset = jax.jit(jax.vmap(env.reset))
    s = reset(jax.random.split(jax.random.PRNGKey(0), n))
    assert s.obs.shape == (n, 69) and env.obs_dim == 69 and env.act_dim == 21
    np.testing.assert_allclose(jnp.linalg.norm(s.obs[:, -2:], axis=1), 1.0, rtol=1e-5)
    up = s.obs[:, hx.HEAD_Z] > 1.5
    assert 3 <= int(up.sum()) <= 13, s.obs[:, hx.HEAD_Z]  # standing_frac 0.5 of 16
    np.testing.assert_allclose(s.obs[up][:, hx.UP_Z], 1.0, atol=1e-5)  # upright starts: torso z axis up
    step = jax.jit(jax.vmap(env.step))
    rows = []
    for _ in range(6):
        prev = s
        s = step(s, jnp.zeros((n, 21)))
        rows.append((prev, s))
    for t, (prev, s1) in enumerate(rows, start=1):
        assert bool((s1.reward >= 0).all() & (s1.reward <= 1).all())
        assert not bool(s1.terminated.any())
        assert bool((s1.truncated == (t == TINY.episode_length)).all())
        if t < TINY.episode_length:  # speed = torso displacement along the command / 0.025 s
            disp = jnp.sum((s1.data.qpos[:, :2] - prev.data.qpos[:, :2]) * prev.direction, axis=1) / 0.025
            np.testing.assert_allclose(s1.metrics['speed'], disp, rtol=1e-4, atol=1e-4)
            changed = ~jnp.all(jnp.isclose(s1.direction, prev.direction), axis=1)
            assert bool((changed == (t % TINY.direction_every == 0)).all()), t
    # standing still upright: ~1/6 (the move term's floor); lying: ~0
    first = rows[0][1]
    assert float(first.reward[up].mean()) > 0.12 and float(first.reward[~up].max()) < 0.05


def test_maze_task_commands_like_the_collector(monkeypatch):
    """The maze fine-tune's starts (free cells), goals (vertex cells, a new one once reached)
    and command (towards the BFS oracle's subgoal: a neighbour cell one step nearer the goal,
    or the goal itself in its cell), checked against the maze's BFS table, no physics (the
    lying pool, made by stepping the humanoid, is the model's rest pose here: the commands read
    only the torso's xy, which init_data sets)."""
    import types

    from mjx_gcrl.env import mazes

    def rest_pool(env, n, batch):
        return jnp.tile(env._qpos0, (n, 1)), jnp.zeros((n, env.mj_model.nv))
    monkeypatch.setattr(hx.HumanoidDirectionEnv, '_lying_pool', rest_pool)
    task = hx.HumanoidMazeTask(TINY, 'tiny', pool_batch=4)
    t = task.tables
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    data = jax.jit(jax.vmap(task.init_data))(jax.random.split(k1, 64))
    direction, goal = jax.jit(jax.vmap(task.first_command))(data, jax.random.split(k2, 64))
    xy, cell, goal_cell = (np.asarray(data.qpos[:, :2]), np.asarray(mazes.cell_of(t, data.qpos[:, :2])),
                           np.asarray(mazes.cell_of(t, goal)))
    assert (cell >= 0).all() and np.asarray(t.vertex)[goal_cell].all()
    assert len(set(cell.tolist())) > 3 and len(set(goal_cell.tolist())) > 2
    dist, free_xy = np.asarray(t.dist), np.asarray(t.free_xy)
    for i in range(64):
        d = np.asarray(direction[i])
        assert abs(np.linalg.norm(d) - 1) < 1e-4
        if cell[i] == goal_cell[i]:
            to_goal = np.asarray(goal[i]) - xy[i]
            assert d @ to_goal / np.linalg.norm(to_goal) > 0.999
            continue
        # the free neighbour cell the command points at is one BFS step nearer the goal
        near = [c for c in range(len(free_xy)) if np.abs(free_xy[c] - free_xy[cell[i]]).sum() == mazes.MAZE_UNIT]
        cos = [d @ (free_xy[c] - xy[i]) / np.linalg.norm(free_xy[c] - xy[i]) for c in near]
        target = near[int(np.argmax(cos))]
        assert max(cos) > 0.999 and dist[target, goal_cell[i]] == dist[cell[i], goal_cell[i]] - 1, i
    # a new goal once within the success radius (0.5), the same one otherwise
    at_goal = data.replace(qpos=data.qpos.at[:, :2].set(goal + 0.3))
    nxt = jax.jit(jax.vmap(lambda g, d, k: task.next_command(types.SimpleNamespace(goal=g), d, 1, k)))
    _, same = nxt(goal, data, jax.random.split(k3, 64))
    _, new = nxt(goal, at_goal, jax.random.split(k3, 64))
    away = np.linalg.norm(xy - np.asarray(goal), axis=1) > 0.5
    assert away.sum() > 50
    np.testing.assert_array_equal(np.asarray(same)[away], np.asarray(goal)[away])
    assert (np.linalg.norm(np.asarray(new) - np.asarray(goal), axis=1) > 0).all()


@pytest.fixture(scope='module')
def expert_dir(env, tmp_path_factory):
    out = str(tmp_path_factory.mktemp('humanoid_expert'))
    cfg = hx.HumanoidExpertConfig(out=out, env_steps=2 * 16, chunk_iterations=1, save_every_s=0.0,
                                  env=TINY, ppo=PPOConfig(num_envs=4, unroll_length=4, num_minibatches=2,
                                                          update_epochs=1, policy_hidden=(16,), value_hidden=(16,)))
    first = hx.train(cfg, env, log=lambda *_: None)
    with open(os.path.join(out, 'progress.csv')) as f:
        assert len(f.read().splitlines()) == 3  # header + 2 iterations
    # a second run with the same --out resumes: one more iteration, not three from scratch
    again = hx.train(dataclasses.replace(cfg, env_steps=3 * 16), env, log=lambda *_: None)
    with open(os.path.join(out, 'progress.csv')) as f:
        lines = f.read().splitlines()
    assert [int(r.split(',')[0]) for r in lines[1:]] == [1, 2, 3]
    assert np.isfinite(first['policy_loss']) and np.isfinite(again['value_loss'])
    return out


# its PPO run compiles the humanoid's physics for 1-2 minutes on a CPU; the resume it also checks
# is expert/train.py's, which test_expert.py checks on the ant in CI
@pytest.mark.slow
def test_trained_file_loads_as_the_humanoid_expert(expert_dir):
    path = os.path.join(expert_dir, 'humanoid_expert.npz')
    with np.load(path) as f:
        card = json.loads(str(f['card']))
    assert (card['body'], card['obs_dim'], card['act_dim'], card['iteration']) == ('humanoid', 69, 21, 3)
    assert card['solver'] == dict(iterations=8, ls_iterations=4)
    policy = expert_policy.load_expert(path, body='humanoid')
    a = jax.jit(policy)(jnp.ones((3, 67)), jnp.array([[1.0, 0.0]] * 3))
    assert a.shape == (3, 21) and float(jnp.abs(a).max()) <= 1.0
    with pytest.raises(ValueError, match='is a humanoid expert, not a ant one'):
        expert_policy.load_expert(path, body='ant')


def test_collection_is_refused_without_a_humanoid_expert(tmp_path, monkeypatch):
    from mjx_gcrl import collect_run
    from mjx_gcrl.expert import check_expert
    missing = str(tmp_path / 'none.npz')
    monkeypatch.setenv('MJX_GCRL_HUMANOID_EXPERT', missing)
    with pytest.raises(ValueError, match=r'no humanoid expert at .*none\.npz.*python -m mjx_gcrl\.expert\.humanoid'):
        check_expert('humanoid')
    with pytest.raises(ValueError, match='no humanoid expert'):
        collect_run.write_dataset('humanoidmaze-tiny-navigate', str(tmp_path / 'ds'), num_episodes=2,
                                  log=lambda *_: None)
    assert not os.path.exists(tmp_path / 'ds') or not os.listdir(tmp_path / 'ds')


@pytest.mark.slow  # a humanoid maze collection and a training run compile for minutes on a CPU
def test_tiny_humanoidmaze_collects_loads_and_trains(expert_dir, tmp_path, monkeypatch):
    from mjx_gcrl import collect, collect_run, datafiles
    monkeypatch.setenv('MJX_GCRL_HUMANOID_EXPERT', os.path.join(expert_dir, 'humanoid_expert.npz'))
    name = 'humanoidmaze-tiny-navigate'
    recipe = dataclasses.replace(collect.load_recipe(name), episode_steps=21)
    card = collect_run.write_dataset(name, str(tmp_path), num_episodes=8, recipe=recipe, log=lambda *_: None)
    assert card['solver'] == dict(iterations=8, ls_iterations=4)
    stem = os.path.join(str(tmp_path), f'{name}-v0')
    raw = datafiles.load_npz(stem + '.npz')
    assert raw['observations'].shape == (8 * 21, 69) and raw['actions'].shape == (8 * 21, 21)
    assert raw['qpos'].shape == (8 * 21, 28) and raw['terminals'].sum() == 8
    assert np.abs(raw['actions']).max() <= 1.0 and np.isfinite(raw['observations']).all()
    np.testing.assert_allclose(raw['observations'][:, :2], raw['qpos'][:, :2], rtol=1e-6)
    ogbench_utils = pytest.importorskip('ogbench.utils')
    ds = ogbench_utils.load_dataset(stem + '.npz', add_info=True)
    assert ds['observations'].shape == (8 * 20, 69)
    from mjx_gcrl import runner
    from mjx_gcrl.config import TrainConfig
    run = str(tmp_path / 'run')
    runner.train_run(TrainConfig(env=name, agent='pi-hiql', dataset_dir=str(tmp_path), run_dir=run, batch_size=16,
                                       hidden_dims=(16, 16), train_steps=4, log_interval=2, eval_interval=4,
                                       eval_episodes=1, eval_episode_length=5, progress=False), log=lambda *_: None)
    with open(os.path.join(run, 'metrics.csv')) as f:
        assert len(f.read().splitlines()) == 3  # header + 2 chunks
    with open(os.path.join(run, 'summary.json')) as f:
        assert json.load(f)['dataset'] == name


def test_shipped_humanoid_expert_loads_as_the_collectors_expert(monkeypatch):
    """mjx_gcrl/assets/humanoid_expert.npz: the humanoid expert the collector uses when
    MJX_GCRL_HUMANOID_EXPERT is unset, trained under the task's current reward, and its
    action follows the commanded direction."""
    from mjx_gcrl.expert import check_expert
    monkeypatch.delenv('MJX_GCRL_HUMANOID_EXPERT', raising=False)
    assert expert_policy.expert_path('humanoid') == expert_policy.asset_path('humanoid')
    check_expert('humanoid')
    _, _, _, card = expert_policy.load_expert_file(body='humanoid')
    assert card['body'] == 'humanoid' and card['obs_dim'] == 69 and card['act_dim'] == 21
    assert card['env']['target_speed'] == hx.HumanoidDirectionConfig().target_speed
    assert card['env_steps'] >= 100_000_000
    policy = expert_policy.load_expert(body='humanoid')
    obs = jnp.zeros((4, 67)).at[:, hx.HEAD_Z].set(1.4).at[:, hx.UP_Z].set(1.0)
    dirs = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    act = np.asarray(policy(obs, dirs))
    assert act.shape == (4, 21) and np.isfinite(act).all() and np.abs(act).max() <= 1.0
    assert np.abs(act[0] - act[2]).max() > 0.1, 'the action ignores the commanded direction'


def shipped_walk(path=None, steps=200, n=4):
    """Speed along the command (per env) and falls of `path` (default: the shipped expert),
    deterministic, from upright starts on the open floor, one command per env, measured as
    bench/bench_expert.py measures it."""
    from bench.bench_expert import make_run
    policy = expert_policy.load_expert(path, body='humanoid')
    env = hx.HumanoidDirectionEnv(dataclasses.replace(TINY, standing_frac=1.0, direction_every=steps,
                                                      episode_length=steps + 1), pool_batch=4)
    speed, falls, _ = make_run(env, policy, steps)(jax.random.split(jax.random.PRNGKey(3), n), 1.0, 0.0, 0.0)
    return np.asarray(speed), float(np.sum(falls))


@pytest.mark.slow  # the humanoid's step compiles for about 2 minutes on a CPU
def test_shipped_humanoid_expert_walks_along_the_command():
    # measured on the 2-core CPU: 1.45-1.71 m/s per env, 1.57 on average, no fall; the chain's
    # iteration-380 policy (trained under a move term full from 1.5 m/s): 0.54-1.04, 0.89, no fall
    speed, falls = shipped_walk()
    assert falls == 0 and (speed > 1.2).all() and speed.mean() > 1.3, (speed, falls)
