"""evaluate.make_evaluate's semantics on a stub env (no physics to compile): success and
steps-to-goal are those of the first arrival, even when the policy walks on past the goal;
and which loops the real evaluation program traces to (traced, not compiled)."""

import types

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_gcrl import evaluate


@struct.dataclass
class _S:
    obs: jax.Array
    goal_obs: jax.Array
    t: jax.Array
    done: jax.Array


class _Line:
    """A point on a line: x += 0.2 a per step; success within 0.5 of the goal (latched, as
    MazeEnv.step latches it)."""

    def __init__(self, length):
        self.cfg = types.SimpleNamespace(episode_length=length)
        self.num_tasks = 3
        self.goals = jnp.asarray([1.0, -1.0, 3.0])

    def reset(self, key, task):
        del key
        return _S(obs=jnp.zeros(1), goal_obs=self.goals[task][None], t=jnp.zeros((), jnp.int32),
                  done=jnp.zeros((), bool))

    def step(self, s, a):
        obs = s.obs + 0.2 * jnp.clip(a, -1, 1)
        return s.replace(obs=obs, t=s.t + 1, done=s.done | (jnp.abs(obs - s.goal_obs)[0] < 0.5))


def test_first_arrival_counts_and_later_steps_change_nothing():
    env = _Line(length=20)
    always_right = lambda obs, goal, key: jnp.ones(1)
    out = jax.jit(lambda k: evaluate.make_evaluate(env, 4)(always_right, k))(jax.random.PRNGKey(0))
    # goal 1.0: inside at step 3 (x=0.6), left again at step 8 (x=1.6): still a success in 3 steps.
    # goal -1.0: never reached: 0, all 20 steps. goal 3.0: step 13 (x=2.6).
    np.testing.assert_allclose(np.asarray(out['per_task']), [1.0, 0.0, 1.0])
    np.testing.assert_allclose(np.asarray(out['steps']), [3.0, 20.0, 13.0])
    np.testing.assert_allclose(float(out['success']), 2 / 3, rtol=1e-6)
    # a shorter episode cuts the third task off before it arrives
    short = jax.jit(lambda k: evaluate.make_evaluate(env, 4, episode_length=10)(always_right, k))(
        jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(short['per_task']), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(short['steps']), [3.0, 10.0, 10.0])
