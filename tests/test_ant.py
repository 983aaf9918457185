"""Ant maze: the MjSpec model against the `ogbench` package's antmaze env (C MuJoCo), MJX
(float32) against the C engine, OGBench's reset procedure, reset/step under jit, and the
C-engine contact rules of mjx_gcrl/env/physics.py.

Two compiled programs (reset, step) on the tiny maze, each used by one test."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_gcrl.env import ant, mazes, physics
from mjx_gcrl.env import EnvConfig, make_env

WALLS = ('cells', 'local', 'near')


def _ogbench_env(name):
    gymnasium = pytest.importorskip('gymnasium')
    pytest.importorskip('ogbench')
    return gymnasium.make(f'antmaze-{name}-v0').unwrapped


def _loco_step(env, a):
    """ogbench's AntEnv.step: physics only (the maze wrapper adds success and teleport)."""
    from ogbench.locomaze.ant import AntEnv
    return AntEnv.step(env, a)[0]


def test_model_matches_ogbench_field_by_field():
    """Every physics field of the compiled model equals ogbench's (ant.xml + maze walls)."""
    ref = _ogbench_env('medium').model
    m = ant.build_ant_spec(mazes.load_maze('medium'), 'cells').compile()
    assert (m.nq, m.nv, m.nu, m.nbody) == (ref.nq, ref.nv, ref.nu, ref.nbody) == (15, 14, 8, 14)
    for f in ('qpos0', 'body_pos', 'body_quat', 'body_ipos', 'body_iquat', 'body_mass', 'body_inertia',
              'jnt_type', 'jnt_axis', 'jnt_range', 'jnt_limited', 'jnt_solref', 'jnt_solimp', 'jnt_margin',
              'dof_armature', 'dof_damping', 'dof_frictionloss', 'dof_invweight0', 'actuator_trnid',
              'actuator_gear', 'actuator_ctrlrange', 'actuator_gainprm', 'actuator_biasprm', 'actuator_acc0'):
        np.testing.assert_array_equal(getattr(m, f), getattr(ref, f), err_msg=f)
    for f in ('timestep', 'integrator', 'cone', 'solver', 'iterations', 'ls_iterations', 'tolerance',
              'ls_tolerance', 'noslip_iterations', 'impratio', 'gravity', 'disableflags', 'enableflags'):
        np.testing.assert_array_equal(getattr(m.opt, f), getattr(ref.opt, f), err_msg=f)
    assert m.stat.meaninertia == ref.stat.meaninertia  # scales the solver's tolerance
    for name in ('floor', 'block_1_3', *ant.ANT_GEOMS):
        a, b = m.geom(name), ref.geom(name)
        for f in ('type', 'size', 'pos', 'quat', 'condim', 'margin', 'gap', 'friction', 'solref', 'solimp',
                  'solmix', 'priority', 'rbound'):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f'{name}.{f}')


@pytest.mark.parametrize('walls', WALLS)
def test_only_ant_pairs_are_collision_candidates(walls):
    """As in OGBench the ant's geoms pair only with the floor and the walls (13 x (1 + walls)),
    never with each other; walls never pair with the floor or each other. MJX's contact
    slots: 225 for 'local', 100 for 'near', whatever the maze; AntMazeEnv keeps the 32
    deepest."""
    maze = mazes.load_maze('medium')
    m = ant.build_ant_spec(maze, walls).compile()
    body = {m.geom(g).id for g in ant.ANT_GEOMS}
    pairs = [(i, j) for i in range(m.ngeom) for j in range(i + 1, m.ngeom)
             if m.body_weldid[m.geom_bodyid[i]] != m.body_weldid[m.geom_bodyid[j]]
             and (m.geom_contype[i] & m.geom_conaffinity[j] or m.geom_contype[j] & m.geom_conaffinity[i])]
    assert all(len(body & {i, j}) == 1 for i, j in pairs)
    n_walls = m.ngeom - 1 - len(body)
    assert len(pairs) == 13 * (1 + n_walls)
    assert n_walls == {'cells': int(maze.grid.sum()), 'local': 8, 'near': 3}[walls]
    if walls != 'cells':
        assert len(mjx.make_data(mjx.put_model(m))._impl.contact.dist) == {'local': 225, 'near': 100}[walls]
    env = make_env(EnvConfig(body='ant', maze='medium', walls=walls))
    assert len(mjx.make_data(env.model)._impl.contact.dist) == 32  # the deepest 32 (AntMazeEnv)


@pytest.mark.parametrize('name', ['medium', 'large', 'giant', 'teleport', 'tiny'])
def test_c_engine_matches_ogbench(name):
    """Our models on MuJoCo's C engine vs ogbench's env (tiny: vs our per-cell model) from the
    same states with the same random actions, the torso kicked towards a wall every 10
    steps: 'cells' identical, 'local' / 'near' equal up to the order of contacts (rounding,
    grown by the ant's chaotic contacts; measured <= 3e-9), walls hit on >= 15% of steps."""
    maze = mazes.load_maze(name)
    models = {w: ant.build_ant_spec(maze, w).compile() for w in WALLS}
    ref = None if name == 'tiny' else _ogbench_env(name)
    ref_model = models['cells'] if ref is None else ref.model
    tables = {w: ant.mocap_wall_table(maze, w) for w in ('local', 'near')}
    rng = np.random.default_rng(0)
    starts, _, toward = ant.near_wall_starts(maze, ref_model.qpos0, rng, 4, offset=(0.0, 0.8))
    wall_ids = [i for i in range(ref_model.ngeom) if ref_model.geom(i).name.startswith('block')]
    worst = {w: 0.0 for w in WALLS}
    hits = steps = 0
    max_move = 0.0
    for k in range(4):
        if ref is not None:
            ref.reset(seed=k)
        dr = mujoco.MjData(ref_model) if ref is None else ref.data
        runs = [(ref_model, dr)] + [(models[w], mujoco.MjData(models[w])) for w in WALLS]
        for mdl, d in runs:
            d.qpos[:], d.qvel[:], d.qacc_warmstart[:] = starts[k], 0.0, 0.0
        for t in range(150):
            a = rng.uniform(-1, 1, 8)
            if t % 10 == 0:  # kick towards the wall (as ogbench's set_state: qvel, then mj_forward)
                v = dr.qvel.copy()
                v[:2] = toward[k] * rng.uniform(1, 4)
                for mdl, d in runs:
                    d.qvel[:] = v
                    mujoco.mj_forward(mdl, d)
            xy0 = dr.qpos[:2].copy()
            for (mdl, d), w in zip(runs, (None, *WALLS)):
                if w in tables:
                    d.mocap_pos[:] = ant.mocap_wall_pos(tables[w], d.qpos[:2])
                if w is None and ref is not None:
                    _loco_step(ref, a)
                else:
                    d.ctrl[:] = a
                    mujoco.mj_step(mdl, d, nstep=5)
            max_move = max(max_move, np.linalg.norm(dr.qpos[:2] - xy0))
            hits += bool(np.isin(dr.contact.geom[:dr.ncon], wall_ids).any())
            steps += 1
            s_ref = np.concatenate([dr.qpos, dr.qvel])
            for (mdl, d), w in zip(runs[1:], WALLS):
                worst[w] = max(worst[w], np.abs(np.concatenate([d.qpos, d.qvel]) - s_ref).max())
    assert hits > 0.15 * steps, hits / steps
    assert worst['cells'] == 0.0, worst
    assert worst['local'] < 1e-6 and worst['near'] < 1e-6, worst
    assert max_move < 2 - ant.ANT_REACH - 0.02  # 'near' is exact at these speeds (kicks up to 4 m/s)


def test_c_contact_rules_match_the_c_engine():
    """physics.py's capsule-box, sphere-box and plane-capsule contacts (float64) against
    the C engine on random poses around a wall box: same contacts, positions, depths and
    frames (plane-capsule with steep capsules, where MJX's own frame differs), for models
    marked with physics.mark (the ant's)."""
    jax.config.update('jax_enable_x64', True)
    try:
        spec = physics.mark(mujoco.MjSpec())
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1]).margin = 0.01
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[2, 2, 1], pos=[0, 0, 1]).margin = 0.01
        for typ in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE):
            b = spec.worldbody.add_body()
            b.add_freejoint()
            g = b.add_geom(type=typ, size=[0.08, 0.2, 0])
            g.margin, g.conaffinity = 0.01, 0  # not with each other
        m = spec.compile()
        mx = mjx.put_model(m)
        collide = jax.jit(jax.vmap(lambda q: mjx.collision(mx, mjx.kinematics(mx, mjx.make_data(mx).replace(qpos=q)))))
        # only marked models get these rules: the point maze keeps MJX's own
        from mujoco.mjx._src.collision_driver import _numeric
        assert _numeric(mx, physics.MARKER) == 1
        assert _numeric(mjx.put_model(mujoco.MjModel.from_xml_string('<mujoco/>')), physics.MARKER) == -1
        rng = np.random.default_rng(0)
        n = 400
        qpos = np.zeros((n, 14))
        for k in range(n):
            for b in range(2):  # near a face, an edge, a corner or the floor
                p = rng.uniform([-2.4, -2.4, -0.05], [2.4, 2.4, 2.3])
                axis = rng.integers(3)
                p[axis] = [[-2, 2], [-2, 2], [0.05, 2]][axis][rng.integers(2)] + rng.uniform(-0.3, 0.3)
                q = rng.standard_normal(4)
                qpos[k, 7 * b:7 * b + 7] = np.concatenate([p, q / np.linalg.norm(q)])
        c = jax.tree_util.tree_map(np.asarray, collide(jnp.asarray(qpos))._impl.contact)
        checked = 0
        for k in range(n):
            d = mujoco.MjData(m)
            d.qpos[:] = qpos[k]
            mujoco.mj_forward(m, d)
            act = c.dist[k] < c.includemargin[k]
            assert act.sum() == d.ncon
            for i in range(d.ncon):
                same = act & (c.geom[k] == d.contact.geom[i]).all(-1)
                j = np.flatnonzero(same)[np.argmin(np.linalg.norm(c.pos[k][same] - d.contact.pos[i], axis=-1))]
                np.testing.assert_allclose(c.pos[k][j], d.contact.pos[i], atol=1e-12)
                np.testing.assert_allclose(c.dist[k][j], d.contact.dist[i], atol=1e-12)
                np.testing.assert_allclose(c.frame[k][j].ravel(), d.contact.frame[i], atol=1e-12)
                checked += 1
        assert checked > 300
    finally:
        jax.config.update('jax_enable_x64', False)


def test_rk4_matches_the_c_engine_float64():
    """physics.step (C's RK4 for rotations) vs mj_step on a tumbling free body with a hinged
    arm under gravity: ~1e-15 in float64, where mjx.step's RK4 differs by ~1e-6 per step."""
    jax.config.update('jax_enable_x64', True)
    try:
        spec = mujoco.MjSpec()
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
        spec.option.timestep = 0.02
        box = spec.worldbody.add_body(pos=[0, 0, 1])
        box.add_freejoint()
        box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.1, 0.2, 0.3], contype=0, conaffinity=0)
        arm = box.add_body(pos=[0.3, 0, 0])
        arm.add_joint(type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0], damping=[0.5, 0, 0])
        arm.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0.5, 0, 0], size=[0.05, 0, 0],
                     contype=0, conaffinity=0)
        m = spec.compile()
        mx = mjx.put_model(m)
        rng = np.random.default_rng(0)
        d = mujoco.MjData(m)
        d.qpos[:] = m.qpos0 + rng.uniform(-0.1, 0.1, m.nq)
        d.qvel[:] = rng.standard_normal(m.nv)
        acts = np.zeros((10, m.nu))

        @jax.jit
        def run(qpos, qvel, acts):
            def body(d, a):
                d = physics.step(mx, d.replace(ctrl=a))
                return d, (d.qpos, d.qvel)
            return jax.lax.scan(body, mjx.make_data(mx).replace(qpos=qpos, qvel=qvel), acts)[1]

        qpos, qvel = run(jnp.asarray(d.qpos), jnp.asarray(d.qvel), jnp.asarray(acts))
        for t, a in enumerate(acts):
            d.ctrl[:] = a
            mujoco.mj_step(m, d)
            np.testing.assert_allclose(np.asarray(qpos[t]), d.qpos, atol=1e-12)
            np.testing.assert_allclose(np.asarray(qvel[t]), d.qvel, atol=1e-12)
    finally:
        jax.config.update('jax_enable_x64', False)


@pytest.fixture(scope='module')
def tiny_env():
    return make_env(EnvConfig(body='ant', maze='tiny'))


def test_reset_matches_ogbench(tiny_env):
    """reset under jit: shapes, no NaN; OGBench's procedure (noisy qpos0, 5 random steps,
    goal observation = that state with xy at the goal; start = fresh noisy qpos0 at the
    start xy), checked against ogbench's env stepped from the same draws, and its noise
    scales against ogbench's own resets."""
    env = tiny_env
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    tasks = jnp.arange(64) % env.num_tasks
    s = jax.jit(jax.vmap(env.reset))(keys, tasks)
    obs, goal_obs = np.asarray(s.obs), np.asarray(s.goal_obs)
    assert obs.shape == goal_obs.shape == (64, 29) and env.obs_dim == 29
    assert np.isfinite(obs).all() and np.isfinite(goal_obs).all()
    qpos0 = np.asarray(env.mj_model.qpos0)
    np.testing.assert_array_equal(goal_obs[:, :2], np.asarray(s.goal_xy))
    assert np.abs(obs[:, :2] - np.asarray(env.task_init)[tasks]).max() <= 1.0 + 1e-6  # U(-1, 1) start noise
    assert np.abs(goal_obs[:, :2] - np.asarray(env.task_goal)[tasks]).max() <= 1.0 + 1e-6
    assert np.abs(obs[:, 2:15] - qpos0[2:]).max() <= 0.1 + 1e-6
    assert 0.05 < obs[:, 2:15].std(0).mean() < 0.065  # U(-0.1, 0.1): 0.0577
    assert 0.08 < obs[:, 15:].std() < 0.12  # 0.1 N(0, 1)
    assert (np.asarray(s.t) == 0).all() and not np.asarray(s.done).any()

    ref = _ogbench_env('medium')
    # the same procedure in ogbench's env, from our draws (key split as in MazeEnv.reset_to)
    for k in range(4):
        k_goal, k_acts, _, _ = jax.random.split(jax.random.split(keys[k], 3)[2], 4)
        d0 = env._init_data(k_goal)
        acts = np.asarray(jax.random.uniform(k_acts, (5, 8), minval=-1.0, maxval=1.0))
        ref.reset(seed=k)
        ref.set_state(np.asarray(d0.qpos, np.float64), np.asarray(d0.qvel, np.float64))
        for a in acts:
            _loco_step(ref, a)
        ref.set_xy(goal_obs[k, :2].astype(np.float64))
        np.testing.assert_allclose(goal_obs[k], ref.get_ob(), atol=1e-4)
    # ogbench's goal observations (after its own random steps): same distribution
    theirs = []
    for k in range(64):
        _, info = ref.reset(seed=100 + k, options=dict(task_id=1))
        theirs.append(info['goal'])
    theirs = np.array(theirs)[:, 2:]
    ours = goal_obs[:, 2:]
    se = np.sqrt(ours.var(0) / len(ours) + theirs.var(0) / len(theirs))
    assert (np.abs(ours.mean(0) - theirs.mean(0)) < 4.5 * se + 1e-3).all()


def test_step_matches_c_engine_and_no_nan(tiny_env):
    """step under jit (vmapped, float32) from states next to the walls vs the C engine
    (float64, our per-cell model, which is ogbench's), 20 steps of random actions: the
    same wall contacts at every step, state error after 20 steps < 1e-3 for 7 of 8
    states and < 1e-4 at the median; success and done flags; no NaN. What is left is
    float32 rounding grown by the ant's chaotic contacts: the C engine itself, started
    1e-6 away, parts by as much (bench/bench_ant.py prints both)."""
    env = tiny_env
    maze, n, steps = env.maze, 8, 20
    rng = np.random.default_rng(1)
    qpos, qvel, _ = ant.near_wall_starts(maze, env.mj_model.qpos0, rng, n, offset=(1.2, 1.6))
    acts = rng.uniform(-1, 1, (n, steps, 8))
    goal = qpos[:, :2] + np.where(np.arange(n)[:, None] % 2 == 0, 0.0, 3.0)  # even: at the start
    wall_geom = jnp.asarray(env.mj_model.geom_conaffinity == 2)

    def one(q, v, g, a, key):
        s0 = env.state_at(key, q, v, g)

        def body(s, u):
            s = env.step(s, u)
            c = s.data._impl.contact
            touch = (wall_geom[c.geom1] | wall_geom[c.geom2]) & (c.dist < c.includemargin)
            return s, (s.obs, touch.any(), s.success, s.done)
        return jax.lax.scan(body, s0, a)

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    s, (obs, touch, success, done) = jax.jit(jax.vmap(one))(
        f32(qpos), f32(qvel), f32(goal), f32(acts), jax.random.split(jax.random.PRNGKey(0), n))
    obs, touch = np.asarray(obs), np.asarray(touch)
    assert obs.shape == (n, steps, 29) and np.isfinite(obs).all()
    assert (np.asarray(s.t) == steps).all()

    ref = ant.build_ant_spec(maze, 'cells').compile()
    errs, c_touch = [], []
    for k in range(n):
        c_obs, c_t = ant.c_rollout(ref, maze, 'cells', qpos[k], qvel[k], acts[k])
        errs.append(np.abs(obs[k, -1] - c_obs[-1]).max())
        c_touch.append(c_t)
        reached = np.linalg.norm(c_obs[:, :2] - goal[k], axis=-1) <= 0.5
        np.testing.assert_array_equal(np.asarray(success[k]), reached)
        np.testing.assert_array_equal(np.asarray(done[k]), np.maximum.accumulate(reached))
    c_touch = np.array(c_touch)
    assert c_touch.mean() > 0.1, 'the test states must touch walls'  # measured 0.17
    assert (touch == c_touch).mean() >= 0.99  # measured: every step
    errs = np.sort(errs)
    assert errs[-2] < 1e-3 and np.median(errs) < 1e-4, errs  # measured max 1.7e-4, median 2.5e-5


def test_teleport_moves_the_torso_only():
    """On the teleport maze a torso within 1.5 of an inbound centre goes to an outbound
    centre; the rest of the state is untouched (eager, no physics)."""
    env = make_env(EnvConfig(body='ant', maze='teleport'))
    m = env.maze
    d = mjx.make_data(env.model)
    d = d.replace(qpos=d.qpos.at[:3].set(jnp.array([*(m.ij_to_xy(m.teleport_in[0]) + [1.0, 0.5]), 0.6])),
                  qvel=jnp.arange(14.0))
    out = env._teleport(d, jax.random.PRNGKey(3))
    outs = m.ij_to_xy(m.teleport_out)
    assert np.min(np.linalg.norm(outs - np.asarray(out.qpos[:2]), axis=1)) < 1e-5
    np.testing.assert_array_equal(out.qpos[2:], d.qpos[2:])
    np.testing.assert_array_equal(out.qvel, d.qvel)
    far = d.replace(qpos=d.qpos.at[:2].set(jnp.asarray(m.ij_to_xy((1, 1)), jnp.float32)))
    np.testing.assert_array_equal(env._teleport(far, jax.random.PRNGKey(3)).qpos, far.qpos)


