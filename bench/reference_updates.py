"""Update-level parity: one reference agent and this project's agent from the same
parameters, fed the same batches, compared after every update.

The reference agent is built by its own `create` (its checkout first on sys.path), its
parameters are copied into this project's layout, and both run N updates on batches drawn
by the reference's own sampler (`HGCDataset` / `GCDataset`) from a random-walk dataset in
OGBench's compact layout. The table gives the largest parameter difference per network and
the losses at the last update: float32 rounding (about 1e-7) means both compute the same
update.

  python bench/reference_updates.py --repo PATH/Eik-HIQL --agent pi_hiql
  python bench/reference_updates.py --repo PATH/ogbench/impls --agent hiql
  python bench/reference_updates.py --repo PATH/ogbench/impls --agent gcivl
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

OURS = {'pi_hiql': 'pi-hiql', 'hiql': 'hiql', 'gcivl': 'gcivl'}


def random_walks(episodes=40, steps=60, seed=0):
    """A 2-d point dataset in OGBench's compact layout (load_dataset(compact_dataset=True))."""
    import numpy as np
    rng = np.random.default_rng(seed)
    acts = rng.uniform(-1, 1, (episodes, steps, 2)).astype(np.float32)
    obs = np.cumsum(0.2 * acts, axis=1) + rng.uniform(-3, 3, (episodes, 1, 2))
    term = np.zeros((episodes, steps), np.float32)
    term[:, -1] = 1
    d = dict(observations=obs.reshape(-1, 2).astype(np.float32), actions=acts.reshape(-1, 2),
             terminals=term.reshape(-1))
    d['valids'] = 1.0 - d['terminals']
    d['terminals'] = np.minimum(d['terminals'] + np.concatenate([d['terminals'][1:], [1.0]]), 1.0)
    d['speed'] = np.ones(len(d['observations']), np.float32)  # pi_hiql's constant speed profile
    return d


def ours_from_reference(rp, hierarchical: bool):
    """The reference's ModuleDict parameters in this project's layout (phi is one module there:
    its target value net reads the online phi)."""
    def actor(p):
        return {'MLP_0': p['actor_net'], 'Dense_0': p['mean_net']}
    heads, target = rp['modules_value']['value_net'], {'heads': rp['modules_target_value']['value_net']}
    if hierarchical:
        return {'value': {'goal_rep': {'MLP_0': rp['modules_goal_rep']['layers_0']}, 'heads': heads},
                'target_value': target, 'low_actor': actor(rp['modules_low_actor']),
                'high_actor': actor(rp['modules_high_actor'])}
    return {'value': {'heads': heads}, 'target_value': target, 'actor': actor(rp['modules_actor'])}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--repo', required=True, help="the reference checkout (holding agents/ and utils/)")
    p.add_argument('--agent', required=True, choices=sorted(OURS))
    p.add_argument('--steps', type=int, default=200)
    p.add_argument('--hidden', type=int, nargs='+', default=[64, 64])
    p.add_argument('--batch', type=int, default=64)
    p.add_argument('--fold-norm', default='weights', help="this project's LayerNorm fold (TrainConfig.fold_norm)")
    args = p.parse_args(argv)
    sys.path.insert(0, os.path.abspath(args.repo))
    sys.path.append(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

    import jax
    import jax.numpy as jnp
    import numpy as np
    from utils.datasets import Dataset, GCDataset, HGCDataset

    from bench.common import table
    from mjx_gcrl import agents
    from mjx_gcrl.agents.common import optimizer, trainable

    jax.config.update('jax_default_matmul_precision', 'highest')
    mod = importlib.import_module(f'agents.{args.agent}')
    cfg = mod.get_config()
    cfg.value_hidden_dims = cfg.actor_hidden_dims = tuple(args.hidden)
    np.random.seed(0)
    ds = {'HGCDataset': HGCDataset, 'GCDataset': GCDataset}[cfg.dataset_class](Dataset.create(**random_walks()), cfg)
    ex = ds.sample(1)
    from agents import agents as registry
    ref = registry[cfg['agent_name']].create(0, ex['observations'], ex['actions'], cfg)

    name = OURS[args.agent]
    ocfg = agents.agent_config(name, value_hidden_dims=tuple(args.hidden), actor_hidden_dims=tuple(args.hidden),
                               fold_norm=args.fold_norm)
    hierarchical = 'hiql' in name
    ag = agents.make_agent(name, jax.random.PRNGKey(0), 2, 2, ocfg)
    params = ours_from_reference(ref.network.params, hierarchical)
    if jax.tree.structure(params) != jax.tree.structure(ag.params):
        raise SystemExit(f'parameter layouts differ:\n{jax.tree.structure(params)}\n{jax.tree.structure(ag.params)}')
    ag = ag.replace(params=params, opt_state=optimizer(ocfg).init(trainable(params)))
    update = jax.jit(lambda a, b: a.update(b))
    keys = ('observations', 'next_observations', 'actions', 'value_goals', 'rewards', 'masks', 'actor_goals',
            'low_actor_goals', 'high_actor_goals', 'high_actor_targets')
    worst = {}
    for _ in range(args.steps):
        batch = ds.sample(args.batch)
        ref, rinfo = ref.update(batch)
        ag, oinfo = update(ag, {k: jnp.asarray(batch[k], jnp.float32) for k in keys if k in batch})
        diff = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))),
                            ours_from_reference(ref.network.params, hierarchical), ag.params)
        for path, v in jax.tree_util.tree_flatten_with_path(diff)[0]:
            net = '/'.join(str(getattr(k, 'key', k)) for k in path[:2 if path[0].key in ('value', 'target_value')
                                                                   else 1])
            worst[net] = max(worst.get(net, 0.0), v)
    losses = {k: v for k, v in rinfo.items() if k.endswith('loss')}
    ours_loss = {'value/value_loss': float(oinfo['value/loss']) + float(oinfo.get('eikonal/loss', 0.0))}
    for k in losses:
        if k != 'value/value_loss':
            ours_loss[k] = float(oinfo[k.replace('actor_loss', 'loss').replace('value/eikonal_loss', 'eikonal/loss')])
    rows = [[net, f'{v:.1e}'] for net, v in sorted(worst.items())]
    rows += [[f'{k} at update {args.steps}', f'{float(v):.5f} / {ours_loss[k]:.5f}'] for k, v in losses.items()]
    table(f'{args.agent}: reference vs mjx_gcrl over {args.steps} updates from the same parameters and batches '
          f'(nets {"x".join(map(str, args.hidden))}, batch {args.batch}, float32, {jax.devices()[0].device_kind})',
          ['network', 'largest |parameter difference| over every update (loss: reference / ours)'], rows,
          f'reference_updates_{args.agent}.md')


if __name__ == '__main__':
    main()
