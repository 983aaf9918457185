"""Humanoid maze: the MjSpec model against the `ogbench` package's humanoidmaze env (C MuJoCo),
its C-engine steps against ogbench's own step(), the observation and reset procedure, and
MJX (float32) against the C engine from near-wall states.

Two compiled programs (a vmapped reset, a vmapped scan of steps) on the medium maze with
'local' walls (the same program size on any maze), shared through a module fixture."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_gcrl.env import humanoid, make_env, mazes
from mjx_gcrl.env.maze import mocap_wall_pos, mocap_wall_table


def _ogbench_env(name='medium'):
    gymnasium = pytest.importorskip('gymnasium')
    pytest.importorskip('ogbench')
    return gymnasium.make(f'humanoidmaze-{name}-v0').unwrapped


def _loco_step(env, a):
    """ogbench's HumanoidEnv.step: physics only (the maze wrapper adds success and teleport)."""
    from ogbench.locomaze.humanoid import HumanoidEnv
    return HumanoidEnv.step(env, a)[0]


def test_model_matches_ogbench_field_by_field():
    """Every physics field of the compiled model equals ogbench's (humanoid.xml + maze walls)."""
    ref = _ogbench_env().model
    m = humanoid.build_humanoid_spec(mazes.load_maze('medium'), 'cells').compile()
    assert (m.nq, m.nv, m.nu, m.nbody, m.njnt) == (ref.nq, ref.nv, ref.nu, ref.nbody, ref.njnt) == (28, 27, 21, 17, 22)
    for f in ('qpos0', 'qpos_spring', 'body_parentid', 'body_pos', 'body_quat', 'body_ipos', 'body_iquat', 'body_mass',
              'body_inertia', 'jnt_type', 'jnt_bodyid', 'jnt_pos', 'jnt_axis', 'jnt_range', 'jnt_limited', 'jnt_solref',
              'jnt_solimp', 'jnt_margin', 'jnt_stiffness', 'dof_armature', 'dof_damping', 'dof_frictionloss',
              'dof_invweight0', 'actuator_trnid', 'actuator_gear', 'actuator_ctrlrange', 'actuator_gainprm',
              'actuator_biasprm', 'actuator_acc0'):
        np.testing.assert_array_equal(getattr(m, f), getattr(ref, f), err_msg=f)
    for f in ('timestep', 'integrator', 'cone', 'solver', 'iterations', 'ls_iterations', 'tolerance',
              'ls_tolerance', 'noslip_iterations', 'impratio', 'gravity', 'disableflags', 'enableflags'):
        np.testing.assert_array_equal(getattr(m.opt, f), getattr(ref.opt, f), err_msg=f)
    assert m.stat.meaninertia == ref.stat.meaninertia  # scales the solver's tolerance
    for name in ('floor', 'block_1_3', *humanoid.HUMANOID_GEOMS):
        a, b = m.geom(name), ref.geom(name)
        for f in ('type', 'size', 'pos', 'quat', 'bodyid', 'condim', 'margin', 'gap', 'friction', 'solref', 'solimp',
                  'solmix', 'priority', 'rbound'):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f'{name}.{f}')


def _pairs(m):
    """Geom-name pairs that MuJoCo's collision filter lets through (not in one body or a
    parent and its child, contype / conaffinity bits shared)."""
    out = set()
    for i in range(m.ngeom):
        for j in range(i + 1, m.ngeom):
            bi, bj = m.body_weldid[m.geom_bodyid[i]], m.body_weldid[m.geom_bodyid[j]]
            if bi == bj or m.body_weldid[m.body_parentid[bi]] == bj or m.body_weldid[m.body_parentid[bj]] == bi:
                continue
            if m.geom_contype[i] & m.geom_conaffinity[j] or m.geom_contype[j] & m.geom_conaffinity[i]:
                out.add(frozenset((m.geom(i).name or f'#{i}', m.geom(j).name or f'#{j}')))
    return out


def test_collision_pairs_match_ogbench():
    """The same candidate pairs as ogbench's model: the humanoid with itself (not parent-child),
    with the floor and with every wall; with 'local' walls, 19 geoms x 8 boxes and no box
    with the floor or another box."""
    ref = _ogbench_env().model
    maze = mazes.load_maze('medium')
    ours = _pairs(humanoid.build_humanoid_spec(maze, 'cells').compile())
    assert ours == _pairs(ref) - {p for p in _pairs(ref) if 'target' in p}  # ogbench's goal marker: no contacts
    local = _pairs(humanoid.build_humanoid_spec(maze, 'local').compile())
    body = set(humanoid.HUMANOID_GEOMS)
    walls = {p for p in local if not p & body}
    assert not walls, walls
    assert sum(1 for p in local if any(n.startswith('local_wall') for n in p)) == len(body) * 8
    assert {p for p in local if p <= body | {'floor'}} == {p for p in ours if p <= body | {'floor'}}


def test_c_engine_matches_ogbench_step():
    """Our models on MuJoCo's C engine (mj_step x 5) vs ogbench's own step() (dm_control-style
    mj_step2 / mj_step / mj_step1) from near-wall states under the same random actions:
    per-cell walls identical, 'local' equal up to the order of contacts (measured <= 3e-7),
    walls touched on >= 10% of steps."""
    ref = _ogbench_env()
    maze = mazes.load_maze('medium')
    models = {w: humanoid.build_humanoid_spec(maze, w).compile() for w in ('cells', 'local')}
    table = mocap_wall_table(maze, 'local')
    rng = np.random.default_rng(0)
    qpos, qvel, _ = humanoid.near_wall_starts(maze, models['cells'], rng, 3)
    wall_ids = [i for i in range(ref.model.ngeom) if ref.model.geom(i).name.startswith('block')]
    worst, hits, steps = {w: 0.0 for w in models}, 0, 0
    for k in range(len(qpos)):
        ref.reset(seed=k)
        ref.set_state(qpos[k], qvel[k])
        runs = {w: mujoco.MjData(m) for w, m in models.items()}
        for w, d in runs.items():
            d.qpos[:], d.qvel[:] = qpos[k], qvel[k]
        for _ in range(40):
            a = rng.uniform(-1, 1, 21)
            _loco_step(ref, a)
            for w, d in runs.items():
                if w == 'local':
                    d.mocap_pos[:] = mocap_wall_pos(table, d.qpos[:2])
                d.ctrl[:] = a
                mujoco.mj_step(models[w], d, nstep=5)
            s = np.concatenate([ref.data.qpos, ref.data.qvel])
            for w, d in runs.items():
                worst[w] = max(worst[w], np.abs(np.concatenate([d.qpos, d.qvel]) - s).max())
            hits += bool(np.isin(ref.data.contact.geom[:ref.data.ncon], wall_ids).any())
            steps += 1
    assert hits >= 0.1 * steps, hits / steps
    assert worst['cells'] == 0.0, worst
    assert worst['local'] < 1e-5, worst


@pytest.fixture(scope='module')
def medium():
    """The medium maze env and its two compiled programs: a vmapped reset and a vmapped scan
    of steps from given states."""
    env = make_env('humanoidmaze-medium-navigate')
    wall = jnp.asarray(env.mj_model.geom_conaffinity == 2)

    def rollout(q, v, g, acts, key):
        def body(s, a):
            s = env.step(s, a)
            c = s.data._impl.contact
            touch = ((wall[c.geom1] | wall[c.geom2]) & (c.dist < c.includemargin)).any()
            return s, (s.obs, jnp.concatenate([s.data.qpos, s.data.qvel]), touch, s.success, s.done)
        return jax.lax.scan(body, env.state_at(key, q, v, g), acts)

    return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(rollout))


def test_interface(medium):
    env = medium[0]
    assert (env.obs_dim, env.act_dim, env.success_radius, env.frame_skip) == (69, 21, 0.5, 5)
    assert env.mj_model.opt.timestep == 0.005 and env.num_random_reset_steps == 40
    assert env.cfg.episode_length == 2000 and make_env('humanoidmaze-tiny').cfg.episode_length == 2000
    giant = make_env('humanoidmaze-giant-stitch')
    assert giant.cfg.episode_length == 4000 and giant.maze.name == 'giant'


@pytest.mark.slow  # minutes of CPU compile: python -m pytest -m slow tests/test_humanoid.py
def test_reset_and_observation_match_ogbench(medium):
    """reset under jit: OGBench's humanoid start pose (torso at z 1.5, a normalised [0, 1)^4
    quaternion, hinges uniform in their ranges, no overlapping geoms, qvel 0.1 N(0, 1)) at
    the noisy task start; the 69-d observation (xy first) equal to ogbench's get_ob() at the
    same state; start and goal observations distributed as ogbench's own resets (the goal
    after 40 random steps: the humanoid has landed)."""
    env, reset, _ = medium
    n, batch = 48, 8  # batches of 8: XLA's CPU runtime was seen to hang on this program at 48 worlds
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    tasks = jnp.arange(n) % env.num_tasks
    parts = [reset(keys[i:i + batch], tasks[i:i + batch]) for i in range(0, n, batch)]
    s = jax.tree_util.tree_map(lambda *x: np.concatenate(x), *parts)
    obs, goal_obs = np.asarray(s.obs, np.float64), np.asarray(s.goal_obs, np.float64)
    qpos, qvel = np.asarray(s.data.qpos, np.float64), np.asarray(s.data.qvel, np.float64)
    assert obs.shape == goal_obs.shape == (n, 69) and np.isfinite(goal_obs).all()
    np.testing.assert_array_equal(obs[:, :2], qpos[:, :2])
    np.testing.assert_array_equal(goal_obs[:, :2], np.asarray(s.goal_xy))
    assert np.abs(obs[:, :2] - np.asarray(env.task_init)[tasks]).max() <= 1.0 + 1e-6
    assert np.abs(goal_obs[:, :2] - np.asarray(env.task_goal)[tasks]).max() <= 1.0 + 1e-6
    assert np.allclose(qpos[:, 2], 1.5) and (qpos[:, 3:7] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(qpos[:, 3:7], axis=1), 1.0, atol=1e-6)
    lo, hi = env.mj_model.jnt_range[1:].T
    assert ((qpos[:, 7:] >= lo - 1e-6) & (qpos[:, 7:] <= hi + 1e-6)).all()
    assert 0.08 < qvel.std() < 0.12

    ref = _ogbench_env()
    for k in range(n):  # the observation, and the C engine's contact test of the pose
        ref.set_state(qpos[k], qvel[k])
        np.testing.assert_allclose(obs[k], ref.get_ob(), atol=2e-5, err_msg=f'reset {k}')
        assert ref.data.ncon == 0
    theirs, their_goals = [], []
    for k in range(n):
        ob, info = ref.reset(seed=100 + k, options=dict(task_id=1 + k % 5))
        theirs.append(ob), their_goals.append(info['goal'])
    for ours_, theirs_ in ((obs, np.array(theirs)), (goal_obs, np.array(their_goals))):
        ours_, theirs_ = ours_[:, 23:54], theirs_[:, 23:54]  # head height, limbs, uprightness, com velocity
        se = np.sqrt(ours_.var(0) / n + theirs_.var(0) / n)
        assert (np.abs(ours_.mean(0) - theirs_.mean(0)) < 5 * se + 1e-3).all(), np.abs(ours_.mean(0) - theirs_.mean(0)) / se
    assert np.median(goal_obs[:, 23]) < 0.5  # landed: the head near the floor after 40 steps (1 s)


@pytest.mark.slow  # minutes of CPU compile: python -m pytest -m slow tests/test_humanoid.py
def test_step_matches_c_engine_and_ogbench(medium):
    """step under jit (vmapped, float32) from near-wall states (landed, pushed towards a wall)
    vs ogbench's own env.step() (C engine, float64), 10 steps of random actions: the same
    wall contacts, states within the C engine's own spread (started 1e-6 away), success
    and done flags, no NaN."""
    env, _, rollout = medium
    maze, n, steps = env.maze, 4, 10
    rng = np.random.default_rng(1)
    cells = humanoid.build_humanoid_spec(maze, 'cells').compile()
    qpos, qvel, _ = humanoid.near_wall_starts(maze, cells, rng, n)
    acts = rng.uniform(-1, 1, (n, steps, 21))
    goal = qpos[:, :2] + np.where(np.arange(n)[:, None] % 2 == 0, 0.0, 3.0)  # even: at the start
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    s, (obs, state, touch, success, done) = rollout(f32(qpos), f32(qvel), f32(goal), f32(acts),
                                                    jax.random.split(jax.random.PRNGKey(0), n))
    obs, state, touch = np.asarray(obs), np.asarray(state), np.asarray(touch)
    assert obs.shape == (n, steps, 69) and np.isfinite(obs).all() and (np.asarray(s.t) == steps).all()

    ref = _ogbench_env()
    errs, c_touch = [], []
    for k in range(n):
        ref.reset(seed=k)
        ref.set_state(qpos[k], qvel[k])
        c_obs, c_state = [], []
        for a in acts[k]:
            c_obs.append(_loco_step(ref, a))
            c_state.append(np.concatenate([ref.data.qpos, ref.data.qvel]))
        c_touch.append(humanoid.c_rollout(cells, qpos[k], qvel[k], acts[k])[1])
        errs.append(np.abs(state[k] - np.array(c_state)).max(-1))
        np.testing.assert_allclose(obs[k, 0], c_obs[0], atol=1e-3)
        reached = np.linalg.norm(np.array(c_obs)[:, :2] - goal[k], axis=-1) <= 0.5
        np.testing.assert_array_equal(np.asarray(success[k]), reached)
        np.testing.assert_array_equal(np.asarray(done[k]), np.maximum.accumulate(reached))
    errs, c_touch = np.array(errs), np.array(c_touch)
    table = '\n'.join(f'start {k}: ' + ' '.join(f'{e:.1e}' for e in errs[k]) for k in range(n))
    assert c_touch.mean() > 0.1, 'the test states must touch walls'
    assert (touch == c_touch).mean() >= 0.95, (touch, c_touch)
    assert errs[:, 0].max() < 1e-3 and np.median(errs[:, -1]) < 1e-2, '|MJX - ogbench| per step:\n' + table
