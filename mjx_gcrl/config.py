"""Run configuration: one frozen dataclass for the CLI, presets derived in one place."""

from __future__ import annotations

import dataclasses
import json
from typing import Literal, Optional, Union

import jax

from mjx_gcrl import agents, collect, sharding
from mjx_gcrl.agents import fused
from mjx_gcrl.data import SamplerConfig
from mjx_gcrl.env import parse_env_name


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Train an offline goal-conditioned agent on an OGBench-format maze dataset."""

    env: str = 'pointmaze-medium-navigate'
    """Dataset name (a card in datasets/, e.g. pointmaze-large-stitch); it also names the env."""
    agent: str = 'pi-hiql'
    """Agent, a name in `mjx_gcrl.agents.AGENTS` (e.g. hiql, gcivl, gciql, gcbc, crl; pi- =
    Eikonal regulariser, constant speed, weight 1); an unknown name lists them all."""
    seeds: int = 1
    """Number of seeds trained together in one program (vmapped)."""
    seed: int = 0
    """First seed; seed k of a multi-seed run equals a single-seed run with --seed seed+k."""
    train_steps: int = 1_000_000
    """Gradient updates per seed."""
    eval_interval: int = 100_000
    """Evaluate (and checkpoint) every this many updates, and at the end."""
    eval_episodes: int = 50
    """Evaluation episodes per task."""
    eval_episode_length: Optional[int] = None
    """Evaluation episode length; default the env's (1000 for point mazes)."""
    log_interval: int = 5_000
    """Updates per compiled chunk; metrics are averaged and written once per chunk."""
    checkpoint_interval_s: float = 600.0
    """Also checkpoint after a chunk when this many seconds have passed since the last
    checkpoint, so a killed run loses at most about this much; 0: only at evaluations.
    Single-process runs only (hosts would disagree on the clock; orbax saves are collective)."""
    batch_size: int = 1024
    """Transitions per update."""
    dataset_dir: str = 'datasets'
    """Where datasets live; a missing one is generated there first."""
    num_episodes: Optional[int] = None
    """Episodes to generate when the dataset is missing (default: the card's)."""
    shard_rotation: Optional[Union[int, Literal['auto']]] = None
    """Train on a sharded dataset (collect.py --output shards) a group of shards at a time, for
    datasets larger than device memory: every this many updates the run moves on to the next
    group of --shard-group shards (index order, cycling), which was copied to the device while
    the current one trained. 'auto': 1000 (4000 for humanoid), the horizon-reduction study's
    interval. Must be a multiple or a divisor of the updates per chunk (min(log_interval,
    eval_interval, train_steps)). None: the whole dataset on the device."""
    shard_group: int = 1
    """Shards per resident group under --shard-rotation (groups are padded to the largest)."""
    run_dir: Optional[str] = None
    """Run directory; default runs/<env>-<agent>-<time>."""
    protocol: str = 'custom'
    """Protocol label written into the run's ledger summary (summary.json): 100k, cpu-smoke
    (their settings are checked before anything compiles; see mjx_gcrl.ledger) or custom."""
    resume: Optional[str] = None
    """Continue the run in this directory from its last checkpoint (flags but devices/distributed/progress ignored)."""
    hidden_dims: Optional[tuple[int, ...]] = None
    """Override every MLP's hidden sizes (OGBench: 512 512 512); for small tests."""
    latent_dim: Optional[int] = None
    """Override the quasimetric's latent size (qrl, pi-qrl, pi-hiqrl; OGBench: 512); for small tests."""
    eikonal_weight: Optional[float] = None
    """Override the Eikonal weight (pi- agents: 1.0)."""
    eikonal_speed: Optional[Literal['constant', 'linear', 'exponential']] = None
    """Override the Eikonal speed profile."""
    eikonal_variant: Optional[Literal['eikonal', 'hjb']] = None
    """Override the regulariser form: the Eikonal residual or the HJB-style directional one."""
    eikonal_obstacle: Optional[bool] = None
    """Add the obstacle term (points inside wall cells; 2-d point maze only)."""
    discount: Optional[float] = None
    """Override the preset discount (0.99; 0.995 on giant and humanoid mazes)."""
    value_goal_probs: Optional[tuple[float, float, float]] = None
    """Value-goal mix (current state, same-trajectory future, random state); preset 0.2 0.5 0.3, CRL 0 1 0."""
    actor_goal_probs: Optional[tuple[float, float, float]] = None
    """Actor-goal mix (current, trajectory, random); preset 0 1 0, stitch 0 0.5 0.5, explore 0 0 1
    (GCBC: 0 1 0 on every dataset, as OGBench runs it)."""
    dtype: Literal['float32', 'bfloat16'] = 'float32'
    """Matmul compute dtype of the networks (parameters stay float32)."""
    fold_norm: Literal['none', 'weights', 'output'] = 'weights'
    """Leave part of each LayerNorm's work to the Dense after it: 'weights' applies the
    LayerNorm's scale and shift to that Dense's weights instead of to the activations (their
    gradients then come from the weight gradients, not from column sums over the batch);
    'output' also applies the normalisation to the matmul's output (the normalised tensor is
    never written); 'none': flax's order. The same function and parameters (float32 results
    agree to rounding); checkpoints move between the settings."""
    frozen_kernel: Literal['auto', 'xla', 'pallas', 'interpret'] = 'auto'
    """How the value net's passes that no gradient goes through run (the target net's, and the
    one the actors' AWR weights read): 'xla', the flax modules; 'pallas', fused Pallas kernels,
    one per hidden layer, with the LayerNorms folded in (a GPU; `mjx_gcrl.agents.fused`); 'interpret',
    the same kernels in Pallas' interpreter (any backend, slow: for tests); 'auto', 'pallas'
    for bfloat16 on a single NVIDIA GPU (compute capability 8.0 or more; +18% seed-updates/s
    for 8 Pi-HIQL seeds on an H100), else 'xla'. The same function and parameters."""
    devices: int = 0
    """Devices the seeds are split over (0: as many visible ones as split --seeds evenly); must divide --seeds."""
    distributed: bool = False
    """Several hosts: call jax.distributed.initialize() first (it reads JAX_COORDINATOR_ADDRESS etc.; see README)."""
    progress: bool = True
    """Show a progress bar."""


def check(cfg: TrainConfig) -> TrainConfig:
    """Refuse impossible configs before anything compiles."""
    if cfg.agent not in agents.AGENTS:
        raise ValueError(f'unknown agent {cfg.agent!r}; available: {", ".join(sorted(agents.AGENTS))}')
    names = collect.dataset_names()
    base = cfg.env[:-3] if cfg.env.endswith('-v0') else cfg.env
    if base not in names:
        raise ValueError(f'unknown env/dataset {cfg.env!r}; available: {", ".join(names)}')
    for f in ('seeds', 'train_steps', 'eval_interval', 'eval_episodes', 'log_interval', 'batch_size'):
        if getattr(cfg, f) < 1:
            raise ValueError(f'{f} must be >= 1, got {getattr(cfg, f)}')
    if cfg.eval_interval % cfg.log_interval and cfg.log_interval % cfg.eval_interval:
        raise ValueError(f'eval_interval ({cfg.eval_interval}) and log_interval ({cfg.log_interval}) must divide '
                         'one another')
    if cfg.train_steps % chunk_steps(cfg):
        raise ValueError(f'train_steps ({cfg.train_steps}) must be a multiple of min(log_interval, eval_interval) '
                         f'({chunk_steps(cfg)})')
    if cfg.discount is not None and not 0 < cfg.discount < 1:
        raise ValueError(f'discount must be in (0, 1), got {cfg.discount}')
    if not 0 <= cfg.checkpoint_interval_s < float('inf'):
        raise ValueError(f'checkpoint_interval_s must be >= 0 seconds (0: only at evaluations), '
                         f'got {cfg.checkpoint_interval_s}')
    check_rotation(cfg)
    sharding.mesh_size(cfg.devices, cfg.seeds)  # the devices exist and split the seeds evenly
    presets(cfg)  # builds and checks the agent and sampler configs
    return cfg


def _triton_gpu() -> bool:
    """An NVIDIA GPU of compute capability 8.0 or more (Triton's bfloat16 matmuls), the
    kind the fused kernels were measured on."""
    if jax.default_backend() != 'gpu':
        return False
    cc = getattr(jax.devices()[0], 'compute_capability', None)  # CUDA devices only, e.g. '9.0'
    try:
        return cc is not None and float(cc) >= 8.0
    except ValueError:
        return False


def resolve_frozen_kernel(cfg: TrainConfig) -> str:
    """TrainConfig.frozen_kernel with 'auto' decided: the fused kernels for bfloat16 on one
    NVIDIA GPU of compute capability 8.0 or more, with hidden widths their tiles take.

    XLA's partitioner cannot split a Pallas call over a mesh (it would gather every seed onto
    every device), so 'pallas' is refused for a run over several devices."""
    devices = sharding.mesh_size(cfg.devices, cfg.seeds)
    if cfg.frozen_kernel == 'auto':
        widths = fused.triton_widths(cfg.hidden_dims or (512,))  # None: the presets' 512s
        return 'pallas' if cfg.dtype == 'bfloat16' and widths and _triton_gpu() and devices == 1 else 'xla'
    if cfg.frozen_kernel == 'pallas' and not _triton_gpu():
        raise ValueError(f"frozen_kernel='pallas' runs Triton kernels on an NVIDIA GPU of compute capability 8.0 or "
                         f"more; this run's backend is {jax.default_backend()}: pass --frozen-kernel auto, xla, or "
                         "interpret (the same kernels in Pallas' interpreter, slow)")
    if cfg.frozen_kernel == 'pallas' and devices > 1:
        raise ValueError(f"frozen_kernel='pallas' runs on one device, and this run spreads its seeds over {devices}; "
                         "pass --devices 1, or --frozen-kernel xla (or auto, which picks xla here)")
    return cfg.frozen_kernel


def chunk_steps(cfg: TrainConfig) -> int:
    return min(cfg.log_interval, cfg.eval_interval, cfg.train_steps)


DDPGBC_ALPHAS = {
    'gciql': dict(point=0.003, ant=0.3, humanoid=0.1, ant_explore=0.01),
    'crl': dict(point=0.03, ant=0.1, humanoid=0.1, ant_explore=0.003),
}
"""OGBench's behaviour-cloning weight of the DDPG+BC actors per body (hyperparameters.sh),
with the ant's explore datasets apart; pi- agents take their plain form's."""

QRL_ALPHAS = {('point', None): 0.0003, ('ant', None): 0.003, ('ant', 'explore'): 0.001, ('humanoid', None): 0.001}
"""QRL's DDPG+BC alpha per (body, dataset kind) (None: any other kind), OGBench's hyper-parameters."""


ROTATION_PRESET = dict(default=1000, humanoid=4000)
"""--shard-rotation auto: updates per shard group (the horizon-reduction study's intervals)."""


def rotation_updates(cfg: TrainConfig) -> int | None:
    """Updates per shard group under --shard-rotation ('auto' resolved); None: no rotation."""
    if cfg.shard_rotation is None:
        return None
    if cfg.shard_rotation == 'auto':
        return ROTATION_PRESET.get(parse_env_name(cfg.env)[0], ROTATION_PRESET['default'])
    return cfg.shard_rotation


def rotation_call_steps(cfg: TrainConfig) -> int | None:
    """Updates per compiled call under --shard-rotation: a chunk, or a shard group's updates
    where those are fewer (a chunk is then several calls); None: no rotation."""
    n = rotation_updates(cfg)
    return None if n is None else min(n, chunk_steps(cfg))


def check_rotation(cfg: TrainConfig) -> None:
    """Refuse rotation settings the host loop cannot run (the dataset's side is checked by
    mjx_gcrl.rotation, before anything is loaded)."""
    if cfg.shard_rotation is None:
        if cfg.shard_group != 1:
            raise ValueError(f'shard_group ({cfg.shard_group}) sets the shards per group of --shard-rotation, '
                             'which is off; pass --shard-rotation N (or auto) too')
        return
    n = rotation_updates(cfg)
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"shard_rotation must be a number of updates >= 1, 'auto' or None, got {cfg.shard_rotation!r}")
    if cfg.shard_group < 1:
        raise ValueError(f'shard_group must be >= 1 shards, got {cfg.shard_group}')
    c = chunk_steps(cfg)
    if n % c and c % n:
        raise ValueError(
            f'shard_rotation ({n} updates per shard group) and the updates per compiled chunk, min(log_interval, '
            f'eval_interval, train_steps) = {c}, must divide one another: the run changes groups between compiled '
            f'calls. Pass --shard-rotation {-(-n // c) * c} or {_divisor_near(c, n)}, or a --log-interval '
            f'that divides {n}')


def _divisor_near(c: int, n: int) -> int:
    """The largest divisor of c up to n (a rotation interval that splits a chunk of c)."""
    return max(d for d in range(1, min(c, n) + 1) if c % d == 0)


def presets(cfg: TrainConfig):
    """OGBench's per-dataset flags -> (agent config, sampler config). The only place derived
    hyper-parameters are computed."""
    body, maze, kind = parse_env_name(cfg.env)
    is_hiql = cfg.agent.endswith(('hiql', 'hiqrl'))
    family = cfg.agent.removeprefix('pi-')
    discount = cfg.discount or (0.995 if maze == 'giant' or body == 'humanoid' else 0.99)
    over: dict = dict(discount=discount, dtype=cfg.dtype, fold_norm=cfg.fold_norm,
                      frozen_kernel=resolve_frozen_kernel(cfg))
    if cfg.hidden_dims is not None:
        over.update(actor_hidden_dims=tuple(cfg.hidden_dims), value_hidden_dims=tuple(cfg.hidden_dims))
    if cfg.latent_dim is not None:
        over.update(latent_dim=cfg.latent_dim)
    if kind == 'explore' and is_hiql:
        over.update(low_alpha=10.0, high_alpha=10.0)
    if family in DDPGBC_ALPHAS:
        alphas = DDPGBC_ALPHAS[family]
        over['alpha'] = alphas.get(f'{body}_{kind}', alphas[body])
    if cfg.agent == 'qrl' and (body, None) in QRL_ALPHAS:  # pi-qrl keeps its AWR actor's alpha
        over.update(alpha=QRL_ALPHAS.get((body, kind), QRL_ALPHAS[body, None]))
    fields = agents.config_fields(cfg.agent)
    if cfg.frozen_kernel in ('pallas', 'interpret') and 'frozen_kernel' not in fields:
        raise ValueError(f'agent {cfg.agent!r} has no value-net pass without gradient, so frozen_kernel '
                         f'{cfg.frozen_kernel!r} has nothing to run; pass --frozen-kernel auto or xla')
    if cfg.latent_dim is not None and 'latent_dim' not in fields:
        with_latent = sorted(a for a in agents.AGENTS if 'latent_dim' in agents.config_fields(a))
        raise ValueError(f'agent {cfg.agent!r} has no latent space, so --latent-dim does not apply; '
                         f'agents with one: {", ".join(with_latent)}')
    # Agents without a value net, a discount or frozen passes (GCBC, CRL) take what they have.
    acfg = agents.agent_config(cfg.agent, **{k: v for k, v in over.items() if k in fields})
    changes = {k: v for k, v in dict(weight=cfg.eikonal_weight, speed=cfg.eikonal_speed,
                                     variant=cfg.eikonal_variant, obstacle=cfg.eikonal_obstacle).items()
               if v is not None}
    if changes:
        if 'eikonal' not in fields:
            with_eik = sorted(a for a in agents.AGENTS if 'eikonal' in agents.config_fields(a))
            raise ValueError(f'agent {cfg.agent!r} has no Eikonal term, so --eikonal-* flags do not apply; '
                             f'agents with one: {", ".join(with_eik)}')
        acfg = dataclasses.replace(acfg, eikonal=dataclasses.replace(acfg.eikonal, **changes))
    samp = dict(discount=discount, subgoal_steps=100 if body == 'humanoid' else 25)
    if family == 'crl':  # its positives: a future state of the row's own trajectory, never the state itself
        samp.update(value_p_curgoal=0.0, value_p_trajgoal=1.0, value_p_randomgoal=0.0)
    if cfg.agent in ('qrl', 'pi-qrl'):  # QRL's value goals are random dataset states
        samp.update(value_p_curgoal=0.0, value_p_trajgoal=0.0, value_p_randomgoal=1.0)
    if family == 'gcbc':
        pass  # OGBench runs GCBC with trajectory goals on every dataset
    elif kind == 'stitch':
        samp.update(actor_p_trajgoal=0.5, actor_p_randomgoal=0.5)
    elif kind == 'explore':
        samp.update(actor_p_trajgoal=0.0, actor_p_randomgoal=1.0)
    for who, probs in (('value', cfg.value_goal_probs), ('actor', cfg.actor_goal_probs)):
        if probs is not None:
            if len(probs) != 3:
                raise ValueError(f'{who}_goal_probs takes 3 numbers (current, trajectory, random), got {probs}')
            samp.update({f'{who}_p_curgoal': probs[0], f'{who}_p_trajgoal': probs[1], f'{who}_p_randomgoal': probs[2]})
    return acfg, SamplerConfig(**samp).check()


def to_json(obj) -> str:
    def conv(o):
        if dataclasses.is_dataclass(o):
            return {f.name: conv(getattr(o, f.name)) for f in dataclasses.fields(o)}
        if isinstance(o, (list, tuple)):
            return [conv(x) for x in o]
        return o
    return json.dumps(conv(obj), indent=1)


def from_json(text: str, source: str = 'the run config') -> TrainConfig:
    """A run's config.json -> TrainConfig. Unknown keys are refused by name (a file written
    by another version, or edited by hand), never dropped silently."""
    d = json.loads(text)
    d = d.get('train', d)
    if not isinstance(d, dict):
        raise ValueError(f'{source}: expected a JSON object of TrainConfig fields, got {type(d).__name__}')
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ValueError(f'{source}: unknown keys {", ".join(unknown)} (TrainConfig has no such fields; '
                         'was it written by another version of mjx_gcrl?)')
    for k in ('hidden_dims', 'value_goal_probs', 'actor_goal_probs'):
        if d.get(k) is not None:
            d[k] = tuple(d[k])
    return TrainConfig(**d)
