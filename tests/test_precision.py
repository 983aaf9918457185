"""--dtype bfloat16: matmuls in bf16, parameters and losses in float32, close to float32."""

import jax
import jax.numpy as jnp
import numpy as np

from mjx_gcrl import agents


def _batch(key, b=64, d=2):
    ks = jax.random.split(key, 8)
    names = ['observations', 'next_observations', 'actions', 'value_goals', 'actor_goals', 'low_actor_goals',
             'high_actor_goals', 'high_actor_targets']
    batch = {n: jax.random.uniform(k, (b, d), minval=-4, maxval=4) for n, k in zip(names, ks)}
    batch['actions'] = jnp.clip(batch['actions'] / 4, -1, 1)
    batch['rewards'], batch['masks'] = -jnp.ones(b), jnp.ones(b)
    return batch


def test_bfloat16_update_matches_float32():
    batch = _batch(jax.random.PRNGKey(1))
    infos = {}
    for dtype in ('float32', 'bfloat16'):
        cfg = agents.agent_config('pi-hiql', value_hidden_dims=(32, 32), actor_hidden_dims=(32, 32), dtype=dtype)
        agent = agents.make_agent('pi-hiql', jax.random.PRNGKey(0), 2, 2, cfg)
        new, info = jax.jit(lambda a, b: a.update(b))(agent, batch)
        assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(new.params))
        infos[dtype] = {k: float(v) for k, v in info.items()}
    for k in ('value/loss', 'eikonal/loss', 'low_actor/loss', 'high_actor/loss'):
        f32, bf16 = infos['float32'][k], infos['bfloat16'][k]
        assert np.isfinite(bf16)
        assert abs(bf16 - f32) <= 0.05 * abs(f32) + 1e-3, (k, f32, bf16)
