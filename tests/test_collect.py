"""Dataset generation: OGBench file layout, the collector's rules, and the CLI."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl import collect, collect_run, datafiles
from mjx_gcrl.env import EnvConfig, PointMazeEnv, mazes


def test_files_cards_and_ogbench_loader(tiny_dataset_dir):
    stem = os.path.join(tiny_dataset_dir, 'pointmaze-tiny-navigate-v0')
    raw = datafiles.load_npz(stem + '.npz')
    val = datafiles.load_npz(stem + '-val.npz')
    assert raw['observations'].shape == (40 * 201, 2) and val['observations'].shape == (4 * 201, 2)
    assert raw['observations'].dtype == np.float32 and raw['terminals'].dtype == bool
    assert raw['terminals'].sum() == 40 and raw['terminals'][200] and not raw['terminals'][199]
    card = json.load(open(stem + '.card.json'))
    assert card['files']['pointmaze-tiny-navigate-v0.npz']['sha256'] == datafiles.checksum(raw)
    assert card['recipe']['kind'] == 'navigate' and card['recipe']['noise'] == 0.5
    assert card['solver'] == dict(iterations=4, ls_iterations=3)  # the point's MJX budget (env.MazeEnv)
    ogbench_utils = pytest.importorskip('ogbench.utils')
    ds = ogbench_utils.load_dataset(stem + '.npz', add_info=True)
    assert ds['observations'].shape == (40 * 200, 2) and ds['next_observations'].shape == (40 * 200, 2)
    np.testing.assert_array_equal(ds['qpos'], ds['observations'])  # point obs = qpos, the state before the step


def test_dataset_steps_follow_the_step_rule_and_cover_the_maze(tiny_dataset_dir):
    raw = datafiles.load_npz(os.path.join(tiny_dataset_dir, 'pointmaze-tiny-navigate-v0.npz'))
    obs, act = raw['observations'], raw['actions']
    assert np.abs(act).max() <= 1.0
    # step rule away from walls: next obs = obs + 0.2 * action
    nxt = np.roll(obs, -1, axis=0)
    same_ep = ~raw['terminals']
    moved = np.linalg.norm(nxt - obs - 0.2 * act, axis=1)
    assert np.median(moved[same_ep]) < 1e-5
    maze = mazes.load_maze('tiny')
    # the free cells are visited, and the goals make episodes move a lot (not random walks)
    cells = np.asarray(mazes.cell_of(mazes.tables(maze), jnp.asarray(obs)))
    assert (cells >= 0).all() and len(np.unique(cells)) == maze.num_free
    disp = np.linalg.norm(obs.reshape(40, 201, 2)[:, -1] - obs.reshape(40, 201, 2)[:, 0], axis=1)
    assert np.mean(np.abs(act).sum(1) > 0.5) > 0.9 and disp.mean() > 2.0


class _StepRuleEnv(PointMazeEnv):
    """The point maze with OGBench's step rule and no contact solver (the collector's own
    logic compiles in seconds), whose recorded qvel of step t+1 is the goal the collector
    held at step t: the collector's goals, never stored in a dataset, can be checked."""

    def physics(self, data, action):
        return data.replace(qpos=data.qpos + 0.2 * jnp.clip(action, -1.0, 1.0))

    def step(self, state, action):
        new = super().step(state, action)
        return new.replace(data=new.data.replace(qvel=state.goal_xy))


def _collect_with_goals(recipe, episodes=64, seed=3):
    """Episodes of `recipe` on the step-rule env: xy [E, T, 2], actions, and goal [E, T-1, 2]
    (the goal of each step but the last)."""
    env = _StepRuleEnv(EnvConfig(maze=recipe.maze))
    rec = jax.jit(collect.make_collect_episodes(env, recipe))(jax.random.split(jax.random.PRNGKey(seed), episodes))
    rec = {k: np.asarray(v) for k, v in rec.items()}
    return env, rec['qpos'], rec['actions'], rec['qvel'][:, 1:]


def _bfs_directions(env, xy, goal):
    """The oracle's unit direction from each xy to the BFS subgoal towards goal's cell."""
    t = env.tables

    def one(p, g):
        sub = mazes.oracle_subgoal(t, p, mazes.cell_of(t, g))
        return (sub - p) / (jnp.linalg.norm(sub - p) + 1e-6)
    flat = jax.jit(jax.vmap(one))(jnp.asarray(xy.reshape(-1, 2)), jnp.asarray(goal.reshape(-1, 2)))
    return np.asarray(flat).reshape(xy.shape)


def _cosines(a, d):
    return np.sum(a * d, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(d, axis=-1) + 1e-9)


def _assert_oracle_with_noise(actions, dirs, noise):
    """The actions are clip(BFS direction + noise * N(0, 1)): their mean cosine to the BFS
    direction is that of the recipe's noise level (simulated from the same directions), not
    of a noise half or twice as large."""
    cos = _cosines(actions, dirs).ravel()
    rng = np.random.default_rng(0)
    d = np.repeat(dirs.reshape(-1, 2), 4, axis=0)

    def expected(sigma):
        return _cosines(np.clip(d + sigma * rng.normal(size=d.shape), -1, 1), d).mean()
    want, half, double = expected(noise), expected(noise / 2), expected(noise * 2)
    assert abs(cos.mean() - want) < 0.01, (cos.mean(), want)
    assert min(abs(want - half), abs(want - double)) > 0.05  # the tolerance tells these apart
    assert np.abs(actions).max() <= 1.0


def test_navigate_collector_follows_the_bfs_oracle_and_resamples_goals_on_success():
    """pointmaze-tiny-navigate's recipe: every action is the BFS oracle's direction towards
    the current goal plus N(0, 0.5^2) noise; a goal is a vertex cell's centre plus OGBench's
    +-1 noise, and a new one is drawn exactly at the steps that reach the goal (within 1.0)."""
    recipe = collect.load_recipe('pointmaze-tiny-navigate')
    assert recipe.noise == 0.5
    env, xy, act, goal = _collect_with_goals(recipe)
    T = xy.shape[1]
    dirs = _bfs_directions(env, xy[:, :-1], goal)
    _assert_oracle_with_noise(act[:, :-1], dirs, recipe.noise)
    # A goal is reached when the step ends within 1.0 of it; the next step has a new goal, and
    # only then does the goal change.
    reached = np.linalg.norm(xy[:, 1:] - goal, axis=-1) <= env.success_radius  # [E, T-1]
    changed = np.any(goal[:, 1:] != goal[:, :-1], axis=-1)                     # [E, T-2]
    np.testing.assert_array_equal(changed, reached[:, :-1])
    assert reached.sum() > 2 * len(xy), reached.sum()  # several goals per episode
    # goals: vertex cells (the tiny maze's 4 corners), within +-1 of the cell centre
    maze = env.maze
    cells = np.asarray(mazes.cell_of(env.tables, jnp.asarray(goal)))
    assert maze.vertex[cells].all() and set(np.unique(cells)) == set(np.flatnonzero(maze.vertex))
    centre = maze.ij_to_xy(maze.free_ij[cells])
    assert np.abs(goal - centre).max() <= 1.0 and np.abs(goal - centre).max() > 0.9
    assert T == recipe.episode_steps


def test_stitch_collector_keeps_one_goal_at_the_stitch_distance():
    """pointmaze-tiny-stitch's recipe: each episode's goal lies `stitch_steps` BFS steps from
    its start cell and stays for the whole episode, even after it is reached; the actions
    follow the oracle with the recipe's noise."""
    recipe = collect.load_recipe('pointmaze-tiny-stitch')
    assert (recipe.kind, recipe.stitch_steps, recipe.episode_steps, recipe.noise) == ('stitch', 2, 51, 0.5)
    env, xy, act, goal = _collect_with_goals(recipe, episodes=128)
    np.testing.assert_array_equal(goal, np.broadcast_to(goal[:, :1], goal.shape))  # one goal per episode
    maze = env.maze
    start = np.asarray(mazes.cell_of(env.tables, jnp.asarray(xy[:, 0])))
    end = np.asarray(mazes.cell_of(env.tables, jnp.asarray(goal[:, 0])))
    np.testing.assert_array_equal(maze.dist[start, end], recipe.stitch_steps)
    assert len(np.unique(start)) == maze.num_free  # every start cell occurs
    dist = np.linalg.norm(xy[:, 1:] - goal, axis=-1)
    reached = dist <= env.success_radius
    assert reached.any(1).mean() > 0.6, reached.any(1).mean()
    # after the first arrival the episode goes on towards the same goal: it stays there
    after = np.arange(dist.shape[1]) >= np.argmax(reached, 1)[:, None]
    assert (dist[after & reached.any(1)[:, None]] < 2.0).mean() > 0.95
    _assert_oracle_with_noise(act[:, :-1], _bfs_directions(env, xy[:, :-1], goal), recipe.noise)


def test_explore_collector_draws_a_new_random_direction_every_few_steps():
    """explore: a uniformly random unit direction, redrawn every `explore_every` steps (at
    t = 0, 10, 20, ...) and held in between; without noise the actions are those directions."""
    recipe = collect.Recipe(maze='tiny', kind='explore', num_episodes=64, episode_steps=60, noise=0.0)
    assert recipe.explore_every == 10 and collect.load_recipe('antmaze-medium-explore').noise == 1.0
    env, xy, act, goal = _collect_with_goals(recipe)
    np.testing.assert_allclose(np.linalg.norm(act, axis=-1), 1.0, atol=1e-5)
    blocks = act.reshape(len(act), 6, 10, 2)
    np.testing.assert_array_equal(blocks, np.broadcast_to(blocks[:, :, :1], blocks.shape))  # held for 10 steps
    first = blocks[:, :, 0]                                                                  # [E, 6, 2]
    assert (np.abs(first[:, 1:] - first[:, :-1]).max(-1) > 1e-3).mean() > 0.98              # redrawn every 10
    angle = np.arctan2(first[..., 1], first[..., 0]).ravel()
    np.testing.assert_allclose(np.histogram(angle, bins=4, range=(-np.pi, np.pi))[0] / angle.size, 0.25, atol=0.05)
    assert np.linalg.norm(first.reshape(-1, 2).mean(0)) < 0.1


def test_val_file_has_its_own_stream_and_is_deterministic(tiny_dataset_dir, tmp_path, monkeypatch):
    """The validation episodes are the card's seed's second stream (collect.KEYS), not the
    training episodes; a second collection writes the same files, and the in-memory
    collector gives them too. Checked on the step-rule env (the seeding is the collector's,
    not the physics')."""
    stem = os.path.join(tiny_dataset_dir, 'pointmaze-tiny-navigate-v0')
    card = json.load(open(stem + '.card.json'))
    assert (card['seed'], card['keys'], card['val_episodes']) == (0, collect.KEYS, 4)
    train, val = datafiles.load_npz(stem + '.npz'), datafiles.load_npz(stem + '-val.npz')
    assert not np.allclose(val['observations'][:201], train['observations'][:201])

    monkeypatch.setattr(collect_run, 'make_env', lambda cfg: _StepRuleEnv(cfg))
    recipe = dataclasses.replace(collect.load_recipe('pointmaze-tiny-navigate'), episode_steps=21)
    cards = [collect_run.write_dataset('pointmaze-tiny-navigate', str(tmp_path / d), num_episodes=10, recipe=recipe,
                                   log=lambda *_: None) for d in ('a', 'b')]
    assert cards[0]['files'] == cards[1]['files'] and cards[0]['val_episodes'] == 1
    files = [{split: datafiles.load_npz(tmp_path / d / f'pointmaze-tiny-navigate-v0{split}.npz') for split in ('', '-val')}
             for d in ('a', 'b')]
    for split in ('', '-val'):
        for k in files[0][split]:
            np.testing.assert_array_equal(files[0][split][k], files[1][split][k])
    env = _StepRuleEnv(EnvConfig(maze='tiny'))
    in_memory = collect.collect(recipe, env, num_episodes=10, val_episodes=1)
    for split, arrays in zip(('', '-val'), in_memory):
        for k in arrays:
            np.testing.assert_array_equal(files[0][split][k], arrays[k], err_msg=k)
    assert not np.allclose(files[0]['-val']['observations'], files[0]['']['observations'][:21])


def test_stitch_goals_are_four_bfs_steps_away():
    maze = mazes.load_maze('medium')
    t = mazes.tables(maze)
    recipe = collect.Recipe(maze='medium', kind='stitch')
    starts = jnp.arange(maze.num_free)
    goals = jax.vmap(lambda k, s: collect._goal_cell(k, recipe, t, s))(jax.random.split(jax.random.PRNGKey(0), maze.num_free), starts)
    d = maze.dist[np.arange(maze.num_free), np.asarray(goals)]
    has4 = (maze.dist == 4).any(1)
    assert (d[has4] == 4).all() and (np.asarray(goals)[~has4] == np.arange(maze.num_free)[~has4]).all()
    nav = jax.vmap(lambda k: collect._goal_cell(k, collect.Recipe(), t, 0))(jax.random.split(jax.random.PRNGKey(1), 500))
    assert maze.vertex[np.asarray(nav)].all() and len(np.unique(np.asarray(nav))) == maze.vertex.sum()


def test_every_pointmaze_dataset_has_a_card():
    names = collect.dataset_names()
    for m in ['medium', 'large', 'giant', 'teleport']:
        for kind in ['navigate', 'stitch']:
            r = collect.load_recipe(f'pointmaze-{m}-{kind}-v0')
            assert r.maze == m and r.kind == kind and r.noise == 0.5
            assert f'pointmaze-{m}-{kind}' in names
    assert collect.load_recipe('pointmaze-giant-navigate').episode_steps == 2001
    assert collect.load_recipe('pointmaze-giant-stitch').num_episodes == 5000


def test_unknown_dataset_lists_valid_ones():
    with pytest.raises(ValueError, match='available: .*pointmaze-medium-navigate'):
        collect.load_recipe('pointmaze-huge-navigate')


def test_every_antmaze_dataset_has_a_card():
    expected = {'navigate': (1000, 1001, 0.2), 'stitch': (5000, 201, 0.2), 'explore': (10000, 501, 1.0)}
    for m in ['medium', 'large', 'giant', 'teleport']:
        for kind in ['navigate', 'stitch', 'explore']:
            if m == 'giant' and kind == 'explore':
                with pytest.raises(ValueError, match='unknown dataset'):
                    collect.load_recipe('antmaze-giant-explore')
                continue
            r = collect.load_recipe(f'antmaze-{m}-{kind}-v0')
            n, t, noise = (500, 2001, 0.2) if (m, kind) == ('giant', 'navigate') else expected[kind]
            assert (r.body, r.maze, r.kind, r.num_episodes, r.episode_steps, r.noise) == ('ant', m, kind, n, t, noise)


def test_tiny_antmaze_dataset_round_trips_and_the_expert_moves(tmp_path):
    """The ant collector with the shipped expert in the loop (noise 0.2): OGBench's layout and
    loader, obs = concat(qpos, qvel) of the state before the step, and the expert walks."""
    import dataclasses

    from mjx_gcrl.expert import policy as expert_policy
    if not os.path.isfile(expert_policy.ASSET_PATH):
        pytest.skip('no shipped ant expert')
    recipe = dataclasses.replace(collect.load_recipe('antmaze-tiny-navigate'), episode_steps=61)
    card = collect_run.write_dataset('antmaze-tiny-navigate', str(tmp_path), num_episodes=8, recipe=recipe,
                                 log=lambda *_: None)
    with open(os.path.join(str(tmp_path), 'antmaze-tiny-navigate-v0.card.json')) as f:
        assert json.load(f)['solver'] == card['solver'] == dict(iterations=8, ls_iterations=4)
    stem = os.path.join(str(tmp_path), 'antmaze-tiny-navigate-v0')
    raw = datafiles.load_npz(stem + '.npz')
    assert raw['observations'].shape == (8 * 61, 29) and raw['actions'].shape == (8 * 61, 8)
    assert raw['qpos'].shape == (8 * 61, 15) and raw['qvel'].shape == (8 * 61, 14)
    np.testing.assert_array_equal(raw['observations'], np.concatenate([raw['qpos'], raw['qvel']], 1))
    assert np.abs(raw['actions']).max() <= 1.0 and raw['terminals'].sum() == 8
    assert card['files']['antmaze-tiny-navigate-v0-val.npz']['episodes'] == 1
    ogbench_utils = pytest.importorskip('ogbench.utils')
    ds = ogbench_utils.load_dataset(stem + '.npz', add_info=True)
    assert ds['observations'].shape == (8 * 60, 29) and ds['next_observations'].shape == (8 * 60, 29)
    xy = raw['observations'][:, :2].reshape(8, 61, 2)
    z = raw['qpos'][:, 2].reshape(8, 61)
    path = np.linalg.norm(np.diff(xy, axis=1), axis=2).sum(1)  # metres walked per episode in 60 steps
    assert np.median(path) > 1.0, path  # zero actions move ~0; the expert walks ~1.5 m/s x 3 s
    assert (z[:, -1] > 0.25).mean() >= 0.75, z[:, -1]  # upright
