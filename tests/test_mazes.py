import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl.env import mazes

LAYOUTS = ['arena', 'medium', 'large', 'giant', 'teleport', 'tiny']


@pytest.mark.parametrize('name', ['medium', 'large', 'giant', 'teleport'])
def test_layouts_match_ogbench(name):
    gymnasium = pytest.importorskip('gymnasium')
    pytest.importorskip('ogbench')
    ref = gymnasium.make(f'pointmaze-{name}-v0').unwrapped
    m = mazes.load_maze(name)
    assert (m.grid == (ref.maze_map == 1)).all()
    assert m.tasks.tolist() == [[list(t['init_ij']), list(t['goal_ij'])] for t in ref.task_infos]
    if name == 'teleport':
        assert m.teleport_in.tolist() == [list(x) for x in ref._teleport_info['teleport_in_ijs']]
        assert m.teleport_out.tolist() == [list(x) for x in ref._teleport_info['teleport_out_ijs']]


@pytest.mark.parametrize('name', LAYOUTS)
def test_merged_walls_cover_exactly(name):
    m = mazes.load_maze(name)
    cover = np.zeros(m.grid.shape, int)
    for i0, j0, i1, j1 in mazes.merge_walls(m.grid):
        cover[i0:i1 + 1, j0:j1 + 1] += 1
    assert (cover == m.grid).all()  # every wall cell once, no free cell
    assert len(m.walls) < m.grid.sum()


def test_bfs_and_vertex_cells_on_tiny():
    m = mazes.load_maze('tiny')  # a ring of 8 cells around a pillar
    c = lambda i, j: m.cell_index[i, j]
    assert m.dist[c(1, 1), c(3, 3)] == 4 and m.dist[c(1, 1), c(1, 3)] == 2 and m.dist[c(2, 1), c(2, 3)] == 4
    assert (m.dist == m.dist.T).all() and (np.diag(m.dist) == 0).all()
    # corners are vertex cells, the middles of the ring's sides are straight hallways
    assert m.vertex[c(1, 1)] and not m.vertex[c(1, 2)] and not m.vertex[c(2, 1)]
    assert m.vertex.sum() == 4


def test_unreachable_cells():
    m = mazes.parse_maze('#####\n#.#.#\n#####\ntask1: 1 1 -> 1 1\n')
    assert m.dist[0, 1] == mazes.UNREACHABLE


@pytest.mark.parametrize('text,msg', [
    ('#####\n#...#\n####\ntask1: 1 1 -> 1 2', 'different lengths'),
    ('#####\n#...#\n#####\n', 'no evaluation tasks'),
    ('#####\n#...#\n#####\ntask1: 0 0 -> 1 1', 'not a free cell'),
    ('#####\n#...#\n##..#\ntask1: 1 1 -> 1 2', 'enclosed'),
    ('#####\n#...#\n#####\ntask1: 1 1 -> 1 2\nfoo: 3', 'unknown key'),
    ('#####\n#...#\n#####\ntask1: 1 1 to 1 2', 'taskN'),
])
def test_malformed_layouts(text, msg):
    with pytest.raises(mazes.MazeError, match=msg):
        mazes.parse_maze(text)


def test_unknown_maze_lists_available():
    with pytest.raises(mazes.MazeError, match='available: .*medium'):
        mazes.load_maze('nope')


def test_xy_ij_round_trip_and_ogbench_rule():
    m = mazes.load_maze('large')
    xy = m.ij_to_xy(m.free_ij)
    assert (np.asarray(mazes.xy_to_ij(jnp.asarray(xy))) == m.free_ij).all()
    # OGBench: i = int((y + 4 + 2) / 4): a point 1.99 from a centre stays in the cell
    assert np.asarray(mazes.xy_to_ij(jnp.array([1.99, -1.99]))).tolist() == [1, 1]
    assert np.asarray(mazes.xy_to_ij(jnp.array([2.01, -2.01]))).tolist() == [0, 2]


def test_oracle_subgoal_matches_ogbench():
    gymnasium = pytest.importorskip('gymnasium')
    pytest.importorskip('ogbench')
    ref = gymnasium.make('pointmaze-large-v0').unwrapped
    m = mazes.load_maze('large')
    t = mazes.tables(m)
    rng = np.random.default_rng(0)
    pts = m.ij_to_xy(m.free_ij[rng.integers(m.num_free, size=200)]) + rng.uniform(-1.9, 1.9, (200, 2))
    goals = rng.integers(m.num_free, size=200)
    ours = np.asarray(jax.jit(jax.vmap(lambda p, g: mazes.oracle_subgoal(t, p, g)))(
        jnp.asarray(pts, jnp.float32), jnp.asarray(goals)))
    for p, g, o in zip(pts, goals, ours):
        sub, _ = ref.get_oracle_subgoal(p, m.ij_to_xy(m.free_ij[g]))
        np.testing.assert_allclose(o, sub, atol=1e-5)


def test_wall_distance():
    m = mazes.load_maze('medium')
    w = jnp.asarray(m.walls)
    # cell (1,1) centre (0,0): walls at x <= -2, y <= -2 -> distance 2
    assert float(mazes.wall_distance(w, jnp.array([0.0, 0.0]))) == pytest.approx(2.0)
    assert float(mazes.wall_distance(w, jnp.array([-3.0, 0.0]))) == 0.0  # inside the wall
    # brute force on the wall cells
    rng = np.random.default_rng(1)
    p = rng.uniform(-4, 28, (100, 2))
    cells = m.ij_to_xy(m.wall_cells_ij())
    d = np.min(np.linalg.norm(np.maximum(np.abs(p[:, None] - cells[None]) - 2.0, 0.0), axis=-1), axis=1)
    np.testing.assert_allclose(np.asarray(mazes.wall_distance(w, jnp.asarray(p, jnp.float32))), d, atol=1e-4)
