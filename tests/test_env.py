"""MJX maze env: reset/step under jit, step rule, teleport, success, and parity with the
`ogbench` package's own environments (C MuJoCo)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_gcrl.env import mazes
from mjx_gcrl.env import EnvConfig, PointMazeEnv
from mjx_gcrl.env.maze import _ring_table
from mjx_gcrl.env.point import build_point_model


@pytest.fixture(scope='module')
def teleport_env():
    return PointMazeEnv(EnvConfig(maze='teleport'))


@pytest.fixture(scope='module')
def scenarios(teleport_env):
    """One compiled program: reset + 40 steps for 3 scripted scenarios (vmapped)."""
    env = teleport_env
    m = env.maze
    inbound = m.ij_to_xy(m.teleport_in[0])
    init = jnp.asarray([inbound + [0.3, 0.0],            # inside an inbound teleport
                        m.ij_to_xy((1, 1)) + [0.5, 0.0],  # cell (1,1), wall to its left: push into it
                        m.ij_to_xy((3, 2))], jnp.float32)  # free corridor
    goal = jnp.asarray([m.ij_to_xy((7, 1)), m.ij_to_xy((1, 1)) - [0.5, 0.0], m.ij_to_xy((1, 2))], jnp.float32)
    acts = jnp.asarray([[0.0, 0.0], [-1.0, 0.0], [0.0, -1.0]], jnp.float32)

    @jax.jit
    def run(keys):
        def one(key, i, g, a):
            s0 = env.reset_to(key, i, g)
            def body(s, _):
                s = env.step(s, a)
                return s, (s.obs, s.success, s.data.qvel)
            s, traj = jax.lax.scan(body, s0, None, length=40)
            return s0, s, traj
        return jax.vmap(one)(keys, init, goal, acts)

    return env, init, goal, run(jax.random.split(jax.random.PRNGKey(0), 3))


def test_reset_and_step_shapes_no_nan(scenarios):
    env, init, goal, (s0, s, (obs, success, qvel)) = scenarios
    assert s0.obs.shape == (3, 2) and obs.shape == (3, 40, 2) and success.shape == (3, 40)
    assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(qvel)).all()
    # OGBench's reset: the observation is the start, the goal observation the goal; qvel ~ 0.1 N(0, 1)
    np.testing.assert_allclose(s0.obs, init, atol=1e-6)
    np.testing.assert_allclose(s0.goal_obs, goal, atol=1e-6)
    assert 0 < float(jnp.abs(s0.data.qvel).max()) < 1.0
    assert (np.asarray(s.t) == 40).all()


def test_teleport_moves_to_an_outbound_centre(scenarios):
    """A step inside an inbound teleport returns the observation from before the jump
    (OGBench's), and the next observation is at an outbound centre."""
    env, init, goal, (s0, s, (obs, success, qvel)) = scenarios
    np.testing.assert_allclose(obs[0, 0], init[0], atol=1e-4)
    outs = env.maze.ij_to_xy(env.maze.teleport_out)
    assert np.min(np.linalg.norm(outs - np.asarray(obs[0, 1]), axis=1)) < 1e-4


@pytest.fixture(scope='module')
def teleport_step(teleport_env):
    """The teleport maze's step of one State, compiled once for this module's tests."""
    return jax.jit(teleport_env.step)


def test_teleport_step_matches_ogbench(teleport_env, teleport_step):
    """From the same states, the teleport maze's step against the ogbench env's own step():
    the observation returned is the one before the jump and success is judged there, the
    physical state is at an outbound centre, the next step starts from it, and a step that
    ends just outside the trigger radius (1.5) does not jump. The exit is uniform over the
    three outbound teleports."""
    ref = _ogbench_env('teleport')
    env, step = teleport_env, teleport_step
    m = env.maze
    inbound = np.asarray(m.ij_to_xy(m.teleport_in[0]))   # (20, 12): a vertical corridor
    outs = np.asarray(m.ij_to_xy(m.teleport_out))
    down = np.array([0.0, -1.0], np.float32)
    # Starts 1.65 above the inbound centre: one step down ends 1.45 from it (a jump); 1.75: 1.55 (none).
    # The goal lies 0.45 below the end of the jumping step: reached before the jump, far from every exit.
    cases = [(inbound + [0.0, 1.65], True), (inbound + [0.0, 1.75], False)]
    for start, jumps in cases:
        goal = start + [0.0, -0.2 - 0.45]
        ref.reset(seed=0)
        ref.set_state(start, np.zeros(2))
        ref.set_goal(goal_xy=goal)
        ob, _, _, _, info = ref.step(down)
        ref_xy = ref.get_xy().copy()
        ob2, *_ = ref.step(down)

        s = env.state_at(jax.random.PRNGKey(0), jnp.asarray(start, jnp.float32), jnp.zeros(2), jnp.asarray(goal, jnp.float32))
        s1 = step(s, jnp.asarray(down))
        s2 = step(s1, jnp.asarray(down))
        np.testing.assert_allclose(s1.obs, ob, atol=1e-4)                 # the observation before the jump
        np.testing.assert_allclose(ob, start - [0.0, 0.2], atol=1e-4)
        assert bool(s1.success) and info['success'] == 1.0                 # judged before any jump
        for xy, nxt in ((np.asarray(s1.data.qpos[:2]), np.asarray(s2.obs)), (ref_xy, ob2)):
            if jumps:
                assert np.min(np.linalg.norm(outs - xy, axis=1)) < 1e-5    # at an outbound centre
                assert np.linalg.norm(nxt - xy) < 0.25                     # the next step starts there
            else:
                np.testing.assert_allclose(xy, start - [0.0, 0.2], atol=1e-4)
    s = env.state_at(jax.random.PRNGKey(0), jnp.asarray(cases[0][0], jnp.float32), jnp.zeros(2), jnp.zeros(2))
    # the single step compiled above, 600 times (a vmapped step would compile the physics again)
    exits = [np.asarray(step(s.replace(key=k), jnp.asarray(down)).data.qpos[:2])
             for k in jax.random.split(jax.random.PRNGKey(1), 600)]
    which = np.argmin(np.linalg.norm(np.asarray(exits)[:, None] - outs[None], axis=-1), axis=1)
    np.testing.assert_allclose(np.bincount(which, minlength=3) / 600, 1 / 3, atol=0.07)


def test_success_radius_is_one_after_the_step(teleport_env, teleport_step):
    """Success is |xy - goal| <= 1.0 (Euclidean), judged at the position after the step's
    physics, as in the ogbench env; `done` latches it. Free corridor at cell (3, 2)."""
    ref = _ogbench_env('teleport')
    env, step = teleport_env, teleport_step
    start = np.asarray(env.maze.ij_to_xy((3, 2)), np.float32)
    still, down = np.zeros(2, np.float32), np.array([0.0, -1.0], np.float32)
    cases = [  # (start, goal, action, success)
        (start, start + [0.99, 0.0], still, True),
        (start, start + [1.01, 0.0], still, False),
        (start, start + [0.0, -0.99], still, True),
        (start, start + [0.7, 0.7], still, True),      # 0.990 away
        (start, start + [0.75, 0.75], still, False),   # 1.061 away, though within 1 on each axis
        (start + [0.0, 1.15], start, down, True),      # 0.95 away after the step, 1.15 before it
        (start + [0.0, 1.25], start, down, False),     # 1.05 after it
    ]
    for xy, goal, a, want in cases:
        s1 = step(env.state_at(jax.random.PRNGKey(0), jnp.asarray(xy, jnp.float32), jnp.zeros(2),
                               jnp.asarray(goal, jnp.float32)), jnp.asarray(a))
        np.testing.assert_allclose(s1.data.qpos, xy + 0.2 * a, atol=1e-5)  # free motion: the step rule exactly
        assert bool(s1.success) == bool(s1.done) == want, (xy, goal, a)
        ref.reset(seed=0)
        ref.set_state(np.asarray(xy, np.float64), np.zeros(2))
        ref.set_goal(goal_xy=np.asarray(goal, np.float64))
        _, _, _, _, info = ref.step(a)
        assert info['success'] == float(want), (xy, goal, a)
    # done stays set after the point leaves the goal; success is the step's own
    s = env.state_at(jax.random.PRNGKey(0), jnp.asarray(start), jnp.zeros(2), jnp.asarray(start + [0.0, -0.9]))
    s = step(step(s, jnp.asarray(down)), jnp.asarray(-down))
    s = step(s, jnp.asarray(-down))
    assert not bool(s.success) and bool(s.done)


def test_walls_stop_the_point_and_free_motion_is_exact(scenarios):
    env, init, goal, (s0, s, (obs, success, qvel)) = scenarios
    # Pushed left into the wall of cell (1,0), whose face is at x = -2: the sphere (r 0.7)
    # moves freely (0.2 a step) to contact at x = -1.3, then rests there, pressed 0.043 into
    # the soft contact, exactly where the ogbench env's C engine rests, with no drift along
    # the wall.
    x, y = np.asarray(obs[1, :, 0]), np.asarray(obs[1, :, 1])
    np.testing.assert_allclose(x[:9], float(init[1, 0]) - 0.2 * np.arange(1, 10), atol=1e-4)
    assert -1.3 - 0.05 < x.min() and abs(x[-1] - -1.343) < 2e-3, x
    np.testing.assert_allclose(x[15:], x[-1], atol=1e-4)  # at rest against the face
    np.testing.assert_allclose(y, float(init[1, 1]), atol=1e-5)
    ref = _ogbench_env('teleport')
    ref.reset(seed=0)
    ref.set_state(np.asarray(init[1], np.float64), np.zeros(2))
    ref_x = [ref.step(np.array([-1.0, 0.0]))[0][0] for _ in range(len(x))]
    np.testing.assert_allclose(x, ref_x, atol=1e-3)
    # success: the goal 0.5 left of the start is reached and flagged
    assert bool(success[1].any())
    # free corridor: qpos += 0.2 * action exactly until the wall is near
    np.testing.assert_allclose(obs[2, 0], init[2] + jnp.array([0.0, -0.2]), atol=1e-5)


def _ogbench_env(name):
    gymnasium = pytest.importorskip('gymnasium')
    pytest.importorskip('ogbench')
    return gymnasium.make(f'pointmaze-{name}-v0').unwrapped


@pytest.mark.parametrize('name', ['arena', 'medium', 'large', 'giant', 'teleport', 'tiny'])
def test_model_matches_ogbench_on_every_layout_c_engine(name):
    """Our MjSpec model with the 8 local wall boxes, stepped by MuJoCo's C engine, against
    OGBench's XML with one box per wall cell: identical trajectories, walls hit included."""
    maze = mazes.load_maze(name)
    ours = build_point_model(EnvConfig(maze=name, walls='local'), maze)
    if name in ('arena', 'tiny'):  # not in ogbench's registry: use our per-cell model as the reference
        ref = build_point_model(EnvConfig(maze=name, walls='cells'), maze)
    else:
        ref = _ogbench_env(name).model
    ring = _ring_table(maze)
    worst, hits = 0.0, 0
    for ep in range(6):
        rng = np.random.default_rng(ep)
        start = maze.ij_to_xy(maze.free_ij[rng.integers(maze.num_free)]) + rng.uniform(-1.5, 1.5, 2)
        dr, do = mujoco.MjData(ref), mujoco.MjData(ours)
        dr.qpos[:] = do.qpos[:] = start
        for _ in range(200):
            a = np.clip(rng.normal(0, 1, 2), -1, 1)
            ij = np.asarray(mazes.xy_to_ij(np.asarray(do.qpos[:2])))
            do.mocap_pos[:] = ring[ij[0], ij[1]]
            expected = dr.qpos + 0.2 * a
            for d, m in ((dr, ref), (do, ours)):
                d.qpos[:] += 0.2 * a
                d.qvel[:] = 0
                mujoco.mj_step(m, d, nstep=5)
            hits += np.abs(dr.qpos - expected).max() > 1e-6
            worst = max(worst, np.abs(dr.qpos - do.qpos).max())
    assert hits > 20, 'the test trajectories must hit walls'
    assert worst < 1e-9


@pytest.mark.parametrize('walls', ['local', 'merged', 'cells'])
def test_only_agent_pairs_are_collision_candidates(walls):
    """Every geom pair that MJX would run a collision function for involves the agent:
    walls never pair with each other or the floor (mocap walls are separate bodies, so
    the contype/conaffinity bits must exclude that), which keeps 'local' at 8 + 1 pairs."""
    maze = mazes.load_maze('medium')
    m = build_point_model(EnvConfig(maze='medium', walls=walls), maze)
    body = m.geom('pointbody').id
    pairs = [(i, j) for i in range(m.ngeom) for j in range(i + 1, m.ngeom)
             if m.geom_bodyid[i] != m.geom_bodyid[j]
             and (m.geom_contype[i] & m.geom_conaffinity[j] or m.geom_contype[j] & m.geom_conaffinity[i])]
    assert all(body in p for p in pairs)
    assert len(pairs) == m.ngeom - 1  # the sphere with the floor and every wall box
    if walls == 'local':
        assert len(pairs) == 9
    d = mujoco.MjData(m)
    d.qpos[:] = maze.ij_to_xy((1, 1)) + [-1.5, -1.5]  # in a corner: touches two walls
    if walls == 'local':
        d.mocap_pos[:] = _ring_table(maze)[1, 1]
    mujoco.mj_forward(m, d)
    assert d.ncon == 3  # floor + 2 walls


@pytest.mark.parametrize('name', ['medium'])
def test_mjx_parity_with_ogbench_env(name):
    """MJX (float32) vs the ogbench env's own step() from the same states with the same
    actions: max |dxy| < 1e-3 over 200 steps, with wall contacts."""
    ref = _ogbench_env(name)
    env = PointMazeEnv(EnvConfig(maze=name))
    n, steps = 8, 200
    rng = np.random.default_rng(0)
    starts = env.maze.ij_to_xy(env.maze.free_ij[rng.integers(env.maze.num_free, size=n)]) + rng.uniform(-1.5, 1.5, (n, 2))
    acts = np.clip(rng.normal(0, 1, (n, steps, 2)) + rng.normal(0, 1, (n, 1, 2)), -1, 1)

    rollout = jax.jit(jax.vmap(env.physics_rollout))
    ours = np.asarray(rollout(jnp.asarray(starts, jnp.float32), jnp.asarray(acts, jnp.float32)))
    worst, hits = 0.0, 0
    for k in range(n):
        ref.reset(seed=k)
        ref.set_state(starts[k], np.zeros(2))
        for t in range(steps):
            before = ref.data.qpos.copy()
            ob, *_ = ref.step(acts[k, t])
            hits += np.abs(ob - (before + 0.2 * acts[k, t])).max() > 1e-4
            worst = max(worst, np.abs(ob - ours[k, t]).max())
    assert hits > 50, 'the test trajectories must hit walls'
    assert worst < 2e-4, worst  # measured 3.7e-5 (medium), 5.0e-5 (giant); the issue asks < 1e-3


