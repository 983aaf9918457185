"""Train and evaluate one seed of a reference implementation, through its own API.

Run by `bench/bench_reference.py` in a separate process, with the reference checkout (a
directory holding its `agents/` and `utils/` packages: OGBench's `impls/`, or the Eikonal
paper's repository) first on sys.path. Nothing of the reference is copied here: this file
only calls its agent's `create` / `update`, its `GCDataset` / `HGCDataset` sampler and its
`evaluate()` in the `ogbench` package's env, the way its own training script does, and
prints one JSON line with the success per task.

  python bench/reference_driver.py --repo PATH --agent pi_hiql --dataset FILE.npz \
      --env pointmaze-medium-navigate-v0 --seed 0 --steps 10000 --hidden 256 256 --batch 256 --episodes 10
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import random
import sys
import time


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--repo', required=True, help='reference checkout holding agents/ and utils/')
    p.add_argument('--agent', required=True, help="the reference's agent module, e.g. hiql, pi_hiql, gcivl")
    p.add_argument('--dataset', required=True, help='OGBench-format .npz (training split)')
    p.add_argument('--env', required=True, help="the ogbench dataset name that names the env, e.g. "
                   "pointmaze-medium-navigate-v0")
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--steps', type=int, default=10_000)
    p.add_argument('--hidden', type=int, nargs='+', default=None, help='every MLP (default: the config\'s)')
    p.add_argument('--batch', type=int, default=None)
    p.add_argument('--discount', type=float, default=None)
    p.add_argument('--episodes', type=int, default=10, help='evaluation episodes per task')
    p.add_argument('--set', nargs='*', default=[], metavar='KEY=VALUE',
                   help="further config fields (python literals), e.g. actor_p_randomgoal=0.5")
    args = p.parse_args(argv)

    repo = os.path.abspath(args.repo)
    if not os.path.isdir(os.path.join(repo, 'agents')):
        sys.exit(f'error: {repo} has no agents/ package (point --repo at OGBench impls/ or the Eik-HIQL checkout)')
    sys.path.insert(0, repo)
    sys.path.append(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    import ast

    import jax
    import numpy as np

    from bench.common import ogbench_locomaze
    ogbench_locomaze()  # the maze envs, also where the manipulation suite's dm_control is missing
    import ogbench
    import ogbench.utils
    from agents import agents as registry
    from utils.datasets import Dataset, GCDataset, HGCDataset
    from utils.evaluation import evaluate

    config = importlib.import_module(f'agents.{args.agent}').get_config()
    if args.hidden:
        config.value_hidden_dims = tuple(args.hidden)
        config.actor_hidden_dims = tuple(args.hidden)
    if args.batch:
        config.batch_size = args.batch
    if args.discount:
        config.discount = args.discount
    for kv in args.set:
        k, v = kv.split('=', 1)
        config[k] = ast.literal_eval(v)

    data = ogbench.utils.load_dataset(args.dataset, compact_dataset=True)
    if 'speed_profile' in config:
        if config['speed_profile'] != 'constant':
            sys.exit('error: only the constant speed profile is driven here')
        data['speed'] = np.ones(len(data['observations']), np.float32)
    dataset_class = {'GCDataset': GCDataset, 'HGCDataset': HGCDataset}[config['dataset_class']]
    train = dataset_class(Dataset.create(**data), config)

    random.seed(args.seed)
    np.random.seed(args.seed)
    example = train.sample(1)
    agent = registry[config['agent_name']].create(args.seed, example['observations'], example['actions'], config)

    t0 = time.time()
    info = {}
    for _ in range(args.steps):
        agent, info = agent.update(train.sample(config['batch_size']))
    jax.block_until_ready(agent)
    train_s = time.time() - t0

    env = ogbench.utils.make_env_and_datasets(args.env, env_only=True)
    per_task = []
    t1 = time.time()
    for task_id in range(1, 6):
        stats, _, _ = evaluate(agent=agent, env=env, task_id=task_id, config=config,
                               num_eval_episodes=args.episodes, num_video_episodes=0, eval_temperature=0)
        per_task.append(float(stats['success']))
    out = dict(impl='reference', repo=os.path.basename(repo.rstrip('/')), agent=args.agent, seed=args.seed,
               steps=args.steps, per_task=per_task, success=float(np.mean(per_task)), train_s=train_s,
               eval_s=time.time() - t1, final={k: float(v) for k, v in info.items() if 'loss' in k})
    print('RESULT ' + json.dumps(out), flush=True)


if __name__ == '__main__':
    main()
