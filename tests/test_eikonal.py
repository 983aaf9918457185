"""The Eikonal regulariser: analytic residuals, finite differences, speed profiles, obstacles, HJB."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl.agents import eikonal
from mjx_gcrl.agents.eikonal import EikonalConfig, make_geometry
from mjx_gcrl.env.mazes import parse_maze, xy_to_ij
from mjx_gcrl.agents.networks import GCValue

speed = jax.jit(eikonal.speed, static_argnums=0)

# Cell (i, j) is centred at (4j - 4, 4i - 4) and spans +-2; the centre cell (2, 2) is a wall.
SMALL = """
#####
#...#
#.#.#
#...#
#####
task1: 1 1 -> 3 3
"""


# Eager op-by-op dispatch of the second-order graphs is slow; compile each (value_fn, cfg) once.
eikonal_loss = jax.jit(eikonal.eikonal_loss, static_argnums=(0, 3))


def _batch(key, b=8, d=2):
    k1, k2, k3 = jax.random.split(key, 3)
    s = jax.random.normal(k1, (b, d))
    return {'observations': s, 'value_goals': s + 1.0 + jax.random.normal(k2, (b, d)),
            'next_observations': s + 0.1 * jax.random.normal(k3, (b, d))}


def _cone(p, s, g):
    """V_h(s, g) = -c_h ||s - g||: |grad_s d| = c_h everywhere except at s = g."""
    return -p['c'][:, None] * jnp.linalg.norm(s - g, axis=-1)[None]


def test_cone_residuals_are_analytic():
    batch = _batch(jax.random.PRNGKey(0))
    cfg = EikonalConfig(weight=1.0)
    loss, info = eikonal_loss(_cone, {'c': jnp.array([1.0, 1.0])}, batch, cfg)
    assert abs(float(loss)) < 1e-10
    np.testing.assert_allclose(info['grad_norm_mean'], 1.0, rtol=1e-6)
    loss, info = eikonal_loss(_cone, {'c': jnp.array([2.0, 0.5])}, batch, EikonalConfig(weight=3.0))
    np.testing.assert_allclose(loss, 3.0 * ((2 - 1) ** 2 + (0.5 - 1) ** 2), rtol=1e-5)
    np.testing.assert_allclose(info['residual_mean'], ((2 - 1) + (0.5 - 1)) / 2, rtol=1e-5)


def test_linear_value_gives_constant_residual():
    w = jnp.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.5]])  # |grad| = 5 and 0.5

    def linear(p, s, g):
        return p @ s.T + 0.0 * g.sum(-1)[None]

    batch = _batch(jax.random.PRNGKey(1), d=3)
    loss, _ = eikonal_loss(linear, w, batch, EikonalConfig(weight=1.0))
    np.testing.assert_allclose(loss, (5 - 1) ** 2 + (0.5 - 1) ** 2, rtol=1e-5)


def test_gradient_flows_through_the_representation():
    # V depends on s only through phi(s, g) = s - g; an s-gradient that skipped phi would be 0.
    def through_rep(p, s, g):
        z = jnp.concatenate([s, g], -1) @ p  # p maps [s; g] -> s - g
        return -jnp.linalg.norm(z, axis=-1)[None].repeat(2, 0)

    d = 3
    p = jnp.concatenate([jnp.eye(d), -jnp.eye(d)], 0)
    loss, info = eikonal_loss(through_rep, p, _batch(jax.random.PRNGKey(2), d=d), EikonalConfig(weight=1.0))
    assert abs(float(loss)) < 1e-10
    np.testing.assert_allclose(info['grad_norm_mean'], 1.0, rtol=1e-6)


def _mlp_value(d):
    net = GCValue((16, 16), rep_dim=4, layer_norm=True, dtype=jnp.float64)
    s = jnp.zeros((1, d))
    params = jax.jit(net.init)(jax.random.PRNGKey(3), s, s)['params']
    params = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64), params)
    return net, params


def test_input_gradient_matches_finite_differences():
    with jax.enable_x64(True):
        d = 3
        net, params = _mlp_value(d)
        value_fn = jax.jit(lambda p, s, g: net.apply({'params': p}, s, g))
        batch = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64), _batch(jax.random.PRNGKey(4), b=5, d=d))
        s, g = batch['observations'], batch['value_goals']
        grads = jax.jit(eikonal.input_gradients, static_argnums=0)(value_fn, params, s, g)  # [H, B, d]
        eps = 1e-6
        fd = np.stack([(value_fn(params, s + eps * e, g) - value_fn(params, s - eps * e, g)) / (2 * eps)
                       for e in np.eye(d)], -1)
        np.testing.assert_allclose(grads, fd, rtol=1e-6, atol=1e-8)
        loss, _ = eikonal_loss(value_fn, params, batch, EikonalConfig(weight=1.0))
        expect = np.sum(np.mean((np.linalg.norm(fd, axis=-1) - 1) ** 2, axis=-1))
        np.testing.assert_allclose(loss, expect, rtol=1e-6)


def test_param_gradient_of_regulariser_matches_finite_differences():
    with jax.enable_x64(True):
        d = 3
        net, params = _mlp_value(d)
        value_fn = lambda p, s, g: net.apply({'params': p}, s, g)
        batch = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64), _batch(jax.random.PRNGKey(5), b=6, d=d))
        for cfg in (EikonalConfig(weight=1.0), EikonalConfig(weight=1.0, variant='hjb')):
            loss_fn = jax.jit(lambda p: eikonal.eikonal_loss(value_fn, p, batch, cfg)[0])
            grad = jax.jit(jax.grad(loss_fn))(params)
            leaves, treedef = jax.tree_util.tree_flatten(params)
            keys = jax.random.split(jax.random.PRNGKey(6), len(leaves))
            u = treedef.unflatten([jax.random.normal(k, x.shape, jnp.float64) for k, x in zip(keys, leaves)])
            eps = 1e-5
            shift = lambda a: jax.tree_util.tree_map(lambda x, y: x + a * y, params, u)
            fd = (loss_fn(shift(eps)) - loss_fn(shift(-eps))) / (2 * eps)
            analytic = sum(jnp.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(grad), jax.tree_util.tree_leaves(u)))
            assert abs(float(analytic)) > 1e-3
            np.testing.assert_allclose(analytic, fd, rtol=1e-5)


@pytest.fixture(scope='module')
def maze_geometry():
    maze = parse_maze(SMALL, 'small')
    # Wall distances: (0, 0) -> 2, (0, -1.5) -> 0.5, (4, 0) -> 2.
    obs = np.array([[0.0, 0.0], [0.0, -1.5], [4.0, 0.0]])
    return maze, make_geometry(maze, obs)


def test_make_geometry(maze_geometry):
    maze, geo = maze_geometry
    np.testing.assert_allclose([geo.d_min, geo.d_max], [0.5, 2.0], rtol=1e-6)
    assert geo.cells.shape == (int(maze.grid.sum()), 4)
    np.testing.assert_allclose(geo.cells[:, 2:] - geo.cells[:, :2], 4.0)


def test_speed_profiles(maze_geometry):
    _, geo = maze_geometry
    pts = jnp.array([[0.0, 0.0], [0.0, -1.0], [0.0, -1.9], [4.0, 0.0]])  # d_obs = 2, 1, 0.1, 2
    d = np.array([2.0, 1.0, 0.1, 2.0])
    np.testing.assert_allclose(speed(EikonalConfig(), geo, pts), 1.0)
    np.testing.assert_allclose(speed(EikonalConfig(speed='linear'), geo, pts), [1.0, 0.5, 0.25, 1.0], rtol=1e-6)
    expect = np.clip(0.1 + 0.9 * np.exp(-(2.0 - d) / 1.5), 0.1, 1.0)
    np.testing.assert_allclose(speed(EikonalConfig(speed='exponential'), geo, pts), expect, rtol=1e-5)
    # Higher-dimensional states use only the leading xy.
    pts4 = jnp.concatenate([pts, jnp.ones((4, 2)) * 7.0], -1)
    np.testing.assert_allclose(speed(EikonalConfig(speed='linear'), geo, pts4), [1.0, 0.5, 0.25, 1.0], rtol=1e-6)


def test_speed_enters_the_residual(maze_geometry):
    _, geo = maze_geometry
    obs = jnp.array([[0.0, 0.0], [0.0, -1.0], [0.0, -1.9]])
    batch = {'observations': obs, 'value_goals': obs + jnp.array([10.0, 0.0])}
    s = np.array([1.0, 0.5, 0.25])
    loss, _ = eikonal_loss(_cone, {'c': jnp.array([2.0, 2.0])}, batch, EikonalConfig(weight=1.0, speed='linear'), geo)
    np.testing.assert_allclose(loss, 2 * np.mean((2 * s - 1) ** 2), rtol=1e-5)


def test_obstacle_points_lie_in_walls(maze_geometry):
    maze, geo = maze_geometry
    pts = eikonal.sample_wall_points(jax.random.PRNGKey(7), geo, 4000)
    ij = np.asarray(xy_to_ij(pts))
    assert maze.grid[ij[:, 0], ij[:, 1]].all()
    assert len({tuple(x) for x in ij}) == int(maze.grid.sum())  # every wall cell is hit


def test_obstacle_term(maze_geometry):
    _, geo = maze_geometry
    batch = _batch(jax.random.PRNGKey(8))
    cfg = EikonalConfig(weight=2.0, obstacle=True, obstacle_weight=0.5, num_obstacle_points=64)
    loss, info = eikonal_loss(_cone, {'c': jnp.array([2.0, 2.0])}, batch, cfg, geo, jax.random.PRNGKey(9))
    data, obstacle = 2 * (2 - 1) ** 2, 2 * (0.1 * 2 - 1) ** 2
    np.testing.assert_allclose(info['obstacle_loss'], obstacle, rtol=1e-5)
    np.testing.assert_allclose(loss, 2.0 * (data + 0.5 * obstacle), rtol=1e-5)
    # With the linear profile the speed inside walls is its floor d_min / d_max = 0.25
    # (the paper's code), not s_min.
    cfg = EikonalConfig(weight=1.0, speed='linear', obstacle=True, num_obstacle_points=64)
    _, info = eikonal_loss(_cone, {'c': jnp.array([2.0, 2.0])}, batch, cfg, geo, jax.random.PRNGKey(9))
    np.testing.assert_allclose(info['obstacle_loss'], 2 * (0.25 * 2 - 1) ** 2, rtol=1e-5)


def test_validate_rejects_impossible_configs(maze_geometry):
    _, geo = maze_geometry
    with pytest.raises(ValueError, match='obs_dim'):
        eikonal.validate(EikonalConfig(weight=1.0, obstacle=True), 4, geo)
    with pytest.raises(ValueError, match='SpeedGeometry'):
        eikonal.validate(EikonalConfig(weight=1.0, speed='linear'), 2, None)
    eikonal.validate(EikonalConfig(weight=1.0, obstacle=True), 2, geo)
    with pytest.raises(ValueError, match='speed'):
        EikonalConfig(speed='cubic')


def test_hjb_variant_sign_and_value():
    """The paper's code's projected residual: S grad_s d . (s' - s) - 1 with d = -V."""
    # V = -c ||s - g||, so d = c ||s - g||: a step of 0.5 away from the goal gives
    # grad_s d . (s' - s) = 0.5 c; towards it, -0.5 c.
    batch = _batch(jax.random.PRNGKey(10))
    s, g = batch['observations'], batch['value_goals']
    step = (g - s) / jnp.linalg.norm(g - s, axis=-1, keepdims=True)
    cfg = EikonalConfig(weight=1.0, variant='hjb')
    c = {'c': jnp.array([1.0, 2.0])}
    loss, info = eikonal_loss(_cone, c, {**batch, 'next_observations': s - 0.5 * step}, cfg)
    # head 1: 0.5 - 1 = -0.5; head 2: 1 - 1 = 0.
    np.testing.assert_allclose(loss, 0.25, rtol=1e-5)
    np.testing.assert_allclose(info['directional_mean'], (0.5 + 1.0) / 2, rtol=1e-5)
    loss, info = eikonal_loss(_cone, c, {**batch, 'next_observations': s + 0.5 * step}, cfg)
    # head 1: -0.5 - 1; head 2: -1 - 1.
    np.testing.assert_allclose(loss, 1.5 ** 2 + 2.0 ** 2, rtol=1e-5)
    np.testing.assert_allclose(info['directional_mean'], -(0.5 + 1.0) / 2, rtol=1e-5)

    w = jnp.array([[1.0, 2.0], [0.0, -1.0]])
    linear = lambda p, s, g: p @ s.T
    u = jnp.array([0.3, 0.4])
    loss, _ = eikonal_loss(linear, w, {**batch, 'next_observations': s + u}, cfg)
    # grad_s d . u = -(w . u): -1.1 and 0.4.
    np.testing.assert_allclose(loss, (-1.1 - 1) ** 2 + (0.4 - 1) ** 2, rtol=1e-5)


def test_geometry_inside_jit_equals_the_eager_one():
    """make_train builds the geometry inside its program (traced observations, chunked map)."""
    from mjx_gcrl.env import mazes as _mazes

    maze = _mazes.load_maze('medium')
    rng = np.random.default_rng(0)
    obs = rng.uniform([-2, -2], [22, 22], (1000, 2)).astype(np.float32)
    eager = eikonal.make_geometry(maze, obs)
    traced = jax.jit(lambda o: eikonal.make_geometry(maze, o, chunk=300))(jnp.asarray(obs))  # 1000 = 3 x 300 + pad
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(traced)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    assert float(traced.d_max) > float(traced.d_min)
