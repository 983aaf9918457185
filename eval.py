"""Evaluate a run's latest checkpoint on its 5 tasks (batched in MJX, or OGBench's own env).

Examples:
  python eval.py --run-dir runs/<run>
  python eval.py --run-dir runs/<run> --eval-episodes 10 --ogbench
"""

import dataclasses
import sys
from typing import Optional

import tyro


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Evaluate the latest checkpoint of a run directory."""

    run_dir: str
    """Run directory written by train.py."""
    eval_episodes: Optional[int] = None
    """Episodes per task (default: the run's)."""
    step: Optional[int] = None
    """Checkpoint step (default: the latest)."""
    ogbench: bool = False
    """Evaluate every seed's policy in the `ogbench` package's own CPU env instead of MJX."""
    value_maps: bool = False
    """Also draw seed 0's value function V(s, g) over the maze for each task's goal (point mazes;
    needs matplotlib: pip install -e ".[plots]") into the run directory: value-taskT-STEP.png, and
    value-maps-STEP.npz, the grids, which `python -m mjx_gcrl.plots` draws beside other runs'."""


def main(argv=None):
    cfg = tyro.cli(EvalConfig, args=argv)
    from mjx_gcrl.evaluate_run import evaluate_run

    try:
        res = evaluate_run(cfg.run_dir, cfg.eval_episodes, cfg.step, cfg.ogbench, cfg.value_maps)
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f'error: {e}')
    for t, v in res['tasks'].items():
        print(f"{t}: {100 * v['mean']:.1f} +- {100 * v['std']:.1f} %")
    print(f"overall: {100 * res['success_mean']:.1f} +- {100 * res['success_std']:.1f} % "
          f"({res['seeds']} seed(s), step {res['step']}, {res['backend']})")


if __name__ == '__main__':
    main()
