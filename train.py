"""Train an offline goal-conditioned agent (default: Pi-HIQL on pointmaze-medium-navigate).

A missing dataset is generated first with MJX. Examples:
  python train.py
  python train.py --env pointmaze-large-stitch --agent hiql --seeds 8
  python train.py --resume runs/<run>
  python train.py --distributed ...    # on every host of a multi-host job (see README)
"""

import sys

import tyro

from mjx_gcrl.config import TrainConfig


def main(argv=None):
    cfg = tyro.cli(TrainConfig, args=argv)
    if cfg.distributed:  # before anything touches a device; imports jax only after --help was served
        from mjx_gcrl import sharding
        sharding.initialize_distributed()
    from mjx_gcrl.runner import train_run  # import jax only after --help has been served

    try:
        res = train_run(cfg)
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        sys.exit(f'error: {e}')
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the run directory says how to resume
        sys.exit(130)
    print(f"{res['env']} {res['agent']}: success {100 * res['success_mean']:.1f} +- {100 * res['success_std']:.1f} % "
          f"over {res['seeds']} seed(s) at step {res['step']} -> {res['config']['run_dir']}/results.json, summary.json")


if __name__ == '__main__':
    main()
