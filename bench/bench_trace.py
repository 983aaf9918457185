"""Tracing and compile time of the programs that hold the physics, with the physics steps
traced once per env (`MazeEnv._substeps` jitted: the default) beside each call site tracing
its own (the baseline), each in a fresh process (JAX's in-process caches would favour
whichever ran second), with its run time and its result, which must be the same in both.

  python bench/bench_trace.py                                   # the CPU tests' one-program run
  python bench/bench_trace.py --programs evaluate --env antmaze-medium-navigate --episodes 50

Programs:
  one-program  collection, 3000 Pi-HIQL updates of 2 seeds and evaluation as one program
               (tests/test_train.py's tiny-maze run; --env pointmaze-tiny-navigate)
  evaluate     the batched evaluation (every task x --episodes) of the BFS oracle steering the
               body's expert on --env; its steps to the goal are the result compared
"""

import argparse
import json
import subprocess
import sys
import time

import jax
import numpy as np

MODES = ('traced once', 'per call site')


def measure(program: str, env_name: str, episodes: int, mode: str, repeats: int = 3) -> dict:
    from mjx_gcrl.env import maze
    if mode == 'per call site':  # the baseline: no jit around the physics steps
        init = maze.MazeEnv.__init__

        def eager_init(self, *a, **k):
            init(self, *a, **k)
            self._substeps = self._frame_steps
        maze.MazeEnv.__init__ = eager_init
    if program == 'one-program':
        from mjx_gcrl.config import TrainConfig
        from mjx_gcrl.trainer import make_train, seed_keys
        cfg = TrainConfig(env=env_name, agent='pi-hiql', seeds=2, train_steps=3000, eval_interval=3000,
                          log_interval=1500, batch_size=256, hidden_dims=(64, 64), eval_episodes=10,
                          eval_episode_length=100, progress=False)
        _, fn = make_train(cfg)
        args = (seed_keys(cfg),)
        result = lambda out: np.asarray(out[1]['per_task']).round(4).tolist()  # noqa: E731
    else:
        from mjx_gcrl import evaluate
        from mjx_gcrl.env import make_env
        env = make_env(env_name)
        run = evaluate.make_evaluate(env, episodes)
        policy = evaluate.oracle_policy(env)  # it reaches goals, so the steps taken depend on the physics
        fn = lambda key: run(policy, key)  # noqa: E731
        args = (jax.random.PRNGKey(0),)
        result = lambda out: (np.asarray(out['per_task']).round(4).tolist(),  # noqa: E731
                              np.asarray(out['steps']).round(2).tolist())
    t = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    lower_s = time.perf_counter() - t
    t = time.perf_counter()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t
    run_s = float('inf')
    for _ in range(repeats):  # the best of `repeats` runs
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        run_s = min(run_s, time.perf_counter() - t)
    return dict(lower_s=lower_s, compile_s=compile_s, run_s=run_s, result=result(out))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--programs', nargs='+', default=['one-program'], choices=['one-program', 'evaluate'])
    p.add_argument('--env', default='pointmaze-tiny-navigate')
    p.add_argument('--episodes', type=int, default=10, help='evaluate: episodes per task')
    p.add_argument('--repeats', type=int, default=3, help='runs of each compiled program (the best is tabled)')
    p.add_argument('--worker', nargs=2, metavar=('PROGRAM', 'MODE'), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        print(json.dumps(measure(a.worker[0], a.env, a.episodes, a.worker[1], a.repeats)))
        return
    from bench.common import table
    rows = []
    for program in a.programs:
        results = {}
        for mode in reversed(MODES):  # the baseline first
            proc = subprocess.run([sys.executable, __file__, '--env', a.env, '--episodes', str(a.episodes),
                                   '--repeats', str(a.repeats), '--worker', program, mode],
                                  capture_output=True, text=True)
            if proc.returncode:
                sys.exit(f'bench_trace.py: the {mode!r} worker failed:\n{proc.stderr[-3000:]}')
            r = results[mode] = json.loads(proc.stdout.strip().splitlines()[-1])
            rows.append([program, a.env, mode, f"{r['lower_s']:.1f}", f"{r['compile_s']:.1f}",
                         f"{r['lower_s'] + r['compile_s']:.1f}", f"{r['run_s']:.2f}"])
        same = results[MODES[0]]['result'] == results[MODES[1]]['result']
        rows[-1].append('same' if same else 'DIFFERENT')
        rows[-2].append('(baseline)')
        if not same:
            print(f'{program}: results differ: {results}', file=sys.stderr)
    table(f'physics traced once per env against once per call site ({jax.devices()[0].platform})',
          ['program', 'env', 'physics', 'trace + lower s', 'compile s', 'total s', 'run s (best)', 'result'], rows,
          'trace.md')


if __name__ == '__main__':
    main()
