"""OGBench datasets on device: the Dataset pytree of transitions and the goal sampler.

Files (validation, .npz IO, checksums, shard indexes) are mjx_gcrl.datafiles'.

`Dataset` turns the N stored steps into transitions exactly as
`ogbench.utils.load_dataset(compact_dataset=False)` does: the last step of every episode
has no action that leads anywhere, so it only survives as the `next_observations` of the
step before it, and an episode of L steps gives L-1 transitions. An index of shards
loads as the one dataset its shards make in order; a group of its shards in rotation
(mjx_gcrl.rotation) is a Dataset padded to a fixed size, of which `valid` rows are data.

`sample` is OGBench's GCDataset/HGCDataset relabelling written with jax.random, so a whole
training step (sampling included) can be jitted and vmapped over seeds. Indices are
int32: datasets up to 2**31 rows.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_gcrl import datafiles
from mjx_gcrl.datafiles import DatasetError


@struct.dataclass
class Dataset:
    """Transitions on device; M = stored steps minus one per episode."""

    observations: jax.Array
    """[M, obs_dim] float32, the state each transition starts from."""
    next_observations: jax.Array
    """[M, obs_dim] float32, the state it leads to."""
    actions: jax.Array
    """[M, act_dim] float32."""
    terminals: jax.Array
    """[M] float32, 1 on the last transition of each trajectory."""
    traj_end: jax.Array
    """[M] int32, index of the last transition of the trajectory holding each index."""
    valid: jax.Array | None = None
    """[] int32: only the first `valid` transitions are data, the rest padding (a shard group
    of a rotation, padded to its largest group's size so one program trains every group);
    None: all M."""

    @property
    def size(self) -> int:
        """M, static under jit (it is a shape)."""
        return self.observations.shape[0]

    @property
    def num(self):
        """The transitions the sampler draws from: `valid`, or M."""
        return self.size if self.valid is None else self.valid


def transitions_from_arrays(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Host-side numpy version of the Dataset fields (validated first)."""
    datafiles.validate(arrays)
    obs = np.asarray(arrays['observations'], dtype=np.float32)
    act = np.asarray(arrays['actions'], dtype=np.float32)
    term = np.asarray(arrays['terminals']).astype(bool)
    keep = ~term                                   # rows that have a successor in their episode
    has_prev = np.concatenate([[False], keep[:-1]])  # rows that are some row's successor
    # A transition is the last of its trajectory when the row after it ends the episode.
    new_term = np.concatenate([term[1:], [True]])[keep].astype(np.float32)
    ends = np.flatnonzero(new_term).astype(np.int32)
    traj_end = ends[np.searchsorted(ends, np.arange(new_term.size))]
    return {
        'observations': obs[keep],
        'next_observations': obs[has_prev],
        'actions': act[keep],
        'terminals': new_term,
        'traj_end': traj_end.astype(np.int32),
    }


def dataset_from_arrays(arrays: Mapping[str, np.ndarray]) -> Dataset:
    """Validated stored steps (numpy) -> Dataset of transitions (jax arrays)."""
    t = transitions_from_arrays(arrays)
    return Dataset(**{k: jnp.asarray(v) for k, v in t.items()})


def shards_transitions(shards: list[dict], verify: bool = True) -> dict[str, np.ndarray]:
    """The Dataset fields (numpy) of `shards` (entries of a `datafiles.read_index` index), in
    order, as one dataset: shard k's trajectory ends are offset by the transitions before it.
    Host memory holds the result and one shard."""
    sizes = [s['rows'] - s['episodes'] for s in shards]
    out, at = None, 0
    for shard, size in zip(shards, sizes):
        t = transitions_from_arrays(datafiles.load_shard(shard, verify))
        if out is None:
            out = {k: np.empty((sum(sizes), *v.shape[1:]), v.dtype) for k, v in t.items()}
        t['traj_end'] = t['traj_end'] + np.int32(at)
        for k, v in t.items():
            out[k][at:at + size] = v
        at += size
    return out


def index_transitions(path: str | os.PathLike, verify: bool = True) -> dict[str, np.ndarray]:
    """`shards_transitions` of every shard of an index: the one dataset they make."""
    return shards_transitions(datafiles.read_index(path)['shards'], verify)


def pad_transitions(t: dict[str, np.ndarray], size: int) -> dict[str, np.ndarray]:
    """The Dataset fields `t` (numpy) padded to `size` transitions, with `valid` set: each
    padding row is a zero one-transition trajectory of its own, which the sampler never
    draws (its indices and random goals lie below `valid`, trajectory goals in their
    own trajectory)."""
    n = len(t['terminals'])
    if n > size:
        raise ValueError(f'cannot pad {n} transitions to {size}')
    out = {k: np.concatenate([v, np.zeros((size - n, *v.shape[1:]), v.dtype)]) for k, v in t.items()}
    out['terminals'][n:] = 1.0
    out['traj_end'][n:] = np.arange(n, size, dtype=np.int32)
    out['valid'] = np.int32(n)
    return out


def load_dataset(path: str | os.PathLike, verify: bool = True) -> Dataset:
    """`load_npz` then `dataset_from_arrays`; an index (`*.index.json`) loads its shards as
    one dataset (each shard's checksum checked first with `verify`)."""
    if datafiles.is_index(path):
        return Dataset(**{k: jnp.asarray(v) for k, v in index_transitions(path, verify).items()})
    return dataset_from_arrays(datafiles.load_npz(path))


# ----------------------------------------------------------------------------------------
# Device memory: what a device-resident Dataset takes

DATASET_DEVICE_FRACTION = 0.85
"""The share of a device's memory (XLA's limit) a dataset may take; the rest holds the
agents, their optimiser state and one batch's activations."""


def bytes_per_transition(obs_dim: int, act_dim: int) -> int:
    """Device bytes of one transition of a Dataset: observations and next_observations
    (float32 [obs_dim] each), actions (float32 [act_dim]), terminals (float32), traj_end (int32)."""
    return 4 * (2 * obs_dim + act_dim) + 4 + 4


def max_transitions(obs_dim: int, act_dim: int, device_bytes: int) -> int:
    """The most transitions whose Dataset fits a device with `device_bytes` of memory
    (DATASET_DEVICE_FRACTION of it), and int32 indices (2**31 - 1)."""
    return min(int(DATASET_DEVICE_FRACTION * device_bytes) // bytes_per_transition(obs_dim, act_dim), 2 ** 31 - 1)


ROTATION_HINT = ('or train on its shards in rotation, a group on the device at a time (collect.py --output shards, '
                 'train.py --shard-rotation auto; README, "Datasets at scale")')


def check_fits_device(transitions: int, obs_dim: int, act_dim: int, device_bytes: int | None,
                      what: str = 'the dataset', copies: int = 1, remedy: str | None = None) -> None:
    """Raises DatasetError if `copies` x `transitions` of these dims do not fit
    `max_transitions` (a rotation holds two shard groups), or `transitions` exceed int32
    indices. `remedy` replaces the advice at the end of the message."""
    per = bytes_per_transition(obs_dim, act_dim)
    remedy = remedy or f'Collect fewer episodes (--num-episodes), use a device with more memory, {ROTATION_HINT}.'
    if transitions > 2 ** 31 - 1:
        raise DatasetError(f'{what} has {transitions:,} transitions; the sampler\'s int32 indices address '
                           f'at most {2 ** 31 - 1:,}. {remedy}')
    if device_bytes is None or copies * transitions <= max_transitions(obs_dim, act_dim, device_bytes):
        return
    held = f'{transitions:,} transitions' if copies == 1 else f'{copies} x {transitions:,} transitions'
    raise DatasetError(
        f'{what} does not fit on the device: {held} x {per} B ({obs_dim}-d observations, {act_dim}-d actions, '
        f'float32) = {copies * transitions * per / 2 ** 30:.2f} GiB on every device, over the '
        f'{DATASET_DEVICE_FRACTION:.0%} of its {device_bytes / 2 ** 30:.2f} GiB that a dataset may take; at most '
        f'{max_transitions(obs_dim, act_dim, device_bytes):,} transitions fit (training keeps '
        f'{"the whole dataset" if copies == 1 else f"{copies} shard groups"} on every device). {remedy}')


# ----------------------------------------------------------------------------------------
# Device side: goal relabelling


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """How `sample` picks goals (OGBench's GCDataset/HGCDataset settings; HIQL defaults).

    Hashable, so it is passed to jit as a static argument.
    """

    value_p_curgoal: float = 0.2
    """Probability that a value goal is the current state."""
    value_p_trajgoal: float = 0.5
    """Probability that a value goal is a future state of the same trajectory."""
    value_p_randomgoal: float = 0.3
    """Probability that a value goal is a uniformly random dataset state."""
    value_geom_sample: bool = True
    """Future value goals at a Geometric(1 - discount) offset (else uniform over the future)."""
    actor_p_curgoal: float = 0.0
    """Probability that an actor goal is the current state."""
    actor_p_trajgoal: float = 1.0
    """Probability that an actor goal is a future state of the same trajectory."""
    actor_p_randomgoal: float = 0.0
    """Probability that an actor goal (and the high-level actor goal) is random."""
    actor_geom_sample: bool = False
    """Future actor goals at a geometric offset (else uniform over the future)."""
    subgoal_steps: int = 25
    """How far ahead the low-level goal / high-level target lies, in transitions."""
    discount: float = 0.99
    """Discount; sets the geometric offset's parameter 1 - discount."""
    gc_negative: bool = True
    """Rewards -1/0 (True) or 0/1 (False) for not-reached / reached."""

    def check(self) -> 'SamplerConfig':
        """Raises ValueError on an inconsistent config; returns self."""
        for who in ('value', 'actor'):
            ps = {n: getattr(self, f'{who}_p_{n}goal') for n in ('cur', 'traj', 'random')}
            for n, p in ps.items():
                if not 0.0 <= p <= 1.0:
                    raise ValueError(f'{who}_p_{n}goal = {p} is not a probability in [0, 1].')
            if abs(sum(ps.values()) - 1.0) > 1e-6:
                raise ValueError(f'{who} goal probabilities cur/traj/random = '
                                 f'{ps["cur"]}/{ps["traj"]}/{ps["random"]} sum to '
                                 f'{sum(ps.values())}, not 1.')
        if not 0.0 < self.discount < 1.0:
            raise ValueError(f'discount = {self.discount} must lie in (0, 1).')
        if self.subgoal_steps < 1:
            raise ValueError(f'subgoal_steps = {self.subgoal_steps} must be at least 1.')
        return self


# Caps the float before the int32 cast (a tiny 1 - discount could exceed int32); any cap
# above every trajectory length gives the same clipped goals.
_MAX_OFFSET = 2 ** 30


def geometric_offsets(key: jax.Array, shape: tuple[int, ...], discount: float) -> jax.Array:
    """int32 samples of Geometric(p = 1 - discount) on {1, 2, ...}, capped at 2**30.

    Inverse CDF: P(K > k) = discount**k, so K = floor(log U / log discount) + 1.
    """
    u = 1.0 - jax.random.uniform(key, shape)        # (0, 1]: U = 1 gives K = 1
    u = jnp.maximum(u, jnp.finfo(u.dtype).tiny)     # log(0) would be -inf
    # log1p of the small p: log(discount) in float32 is 0 for discount within 6e-8 of 1.
    log_q = jnp.log1p(-(1.0 - discount))
    k = jnp.floor(jnp.log(u) / log_q) + 1.0
    return jnp.clip(k, 1.0, float(_MAX_OFFSET)).astype(jnp.int32)


def clipped_ahead(idxs: jax.Array, steps: jax.Array, final: jax.Array) -> jax.Array:
    """min(idxs + steps, final) for steps >= 0, without forming idxs + steps (no int overflow)."""
    return idxs + jnp.minimum(steps, final - idxs)


def future_idxs(key: jax.Array, idxs: jax.Array, final: jax.Array, geom: bool,
                discount: float) -> jax.Array:
    """A future index of the same trajectory, in [min(idx + 1, final), final].

    geom: idx + Geometric offset, clipped to the trajectory end. Else uniform between
    idx + 1 and the end (OGBench's rounding of a uniform interpolation).
    """
    if geom:
        return clipped_ahead(idxs, geometric_offsets(key, idxs.shape, discount), final)
    u = jax.random.uniform(key, idxs.shape)
    lo = jnp.minimum(idxs + 1, final)
    # OGBench rounds lo*u + final*(1-u); final - (final-lo)*u is the same number, computed
    # on the small span so float32 stays exact for datasets beyond 2**24 rows.
    back = jnp.round((final - lo).astype(jnp.float32) * u).astype(jnp.int32)
    return final - jnp.clip(back, 0, final - lo)


def goal_idxs(key: jax.Array, idxs: jax.Array, final: jax.Array, num: int, p_cur: float,
              p_traj: float, geom: bool, discount: float) -> jax.Array:
    """OGBench's sample_goals: current with p_cur, future with p_traj, else uniform in [0, num).

    p_random is implied (1 - p_cur - p_traj). The 1e-6 is OGBench's guard against p_cur = 1;
    it leaves a ~1e-6 chance of a random goal even when p_traj = 1 - p_cur.
    """
    k_rand, k_mid, k_traj, k_cur = jax.random.split(key, 4)
    random = jax.random.randint(k_rand, idxs.shape, 0, num)
    middle = future_idxs(k_mid, idxs, final, geom, discount)
    goal = jnp.where(jax.random.uniform(k_traj, idxs.shape) < p_traj / (1.0 - p_cur + 1e-6),
                     middle, random)
    return jnp.where(jax.random.uniform(k_cur, idxs.shape) < p_cur, idxs, goal)


def sample_idxs(key: jax.Array, dataset: Dataset, batch_size: int,
                cfg: SamplerConfig) -> dict[str, jax.Array]:
    """Like `sample`, but returns the int32 row indices instead of gathered observations.

    Keys: idxs, value_goals, actor_goals, low_actor_goals, high_actor_goals, high_actor_targets.
    """
    cfg.check()
    num = dataset.num  # a padded shard group's padding is never drawn
    k_idx, k_value, k_actor, k_high, k_high_rand, k_pick = jax.random.split(key, 6)
    idxs = jax.random.randint(k_idx, (batch_size,), 0, num)
    final = dataset.traj_end[idxs]
    value = goal_idxs(k_value, idxs, final, num, cfg.value_p_curgoal, cfg.value_p_trajgoal,
                      cfg.value_geom_sample, cfg.discount)
    actor = goal_idxs(k_actor, idxs, final, num, cfg.actor_p_curgoal, cfg.actor_p_trajgoal,
                      cfg.actor_geom_sample, cfg.discount)
    low = clipped_ahead(idxs, cfg.subgoal_steps, final)
    # High level (HGCDataset): a future goal with the target subgoal_steps towards it, or a
    # random goal whose target is simply subgoal_steps ahead in the own trajectory.
    high_traj_goal = future_idxs(k_high, idxs, final, cfg.actor_geom_sample, cfg.discount)
    high_traj_target = clipped_ahead(idxs, cfg.subgoal_steps, high_traj_goal)
    high_rand_goal = jax.random.randint(k_high_rand, (batch_size,), 0, num)
    pick_random = jax.random.uniform(k_pick, (batch_size,)) < cfg.actor_p_randomgoal
    return {
        'idxs': idxs,
        'value_goals': value,
        'actor_goals': actor,
        'low_actor_goals': low,
        'high_actor_goals': jnp.where(pick_random, high_rand_goal, high_traj_goal),
        'high_actor_targets': jnp.where(pick_random, low, high_traj_target),
    }


def sample(key: jax.Array, dataset: Dataset, batch_size: int,
           cfg: SamplerConfig = SamplerConfig()) -> dict[str, jax.Array]:
    """A relabelled batch. Jit with `static_argnames=('batch_size', 'cfg')`.

    Keys: observations, next_observations, actions, value_goals, rewards, masks,
    actor_goals, low_actor_goals, high_actor_goals, high_actor_targets.
    """
    ix = sample_idxs(key, dataset, batch_size, cfg)
    idxs = ix['idxs']
    obs = dataset.observations
    success = (idxs == ix['value_goals']).astype(jnp.float32)
    return {
        'observations': obs[idxs],
        'next_observations': dataset.next_observations[idxs],
        'actions': dataset.actions[idxs],
        'value_goals': obs[ix['value_goals']],
        'rewards': success - (1.0 if cfg.gc_negative else 0.0),
        'masks': 1.0 - success,
        'actor_goals': obs[ix['actor_goals']],
        'low_actor_goals': obs[ix['low_actor_goals']],
        'high_actor_goals': obs[ix['high_actor_goals']],
        'high_actor_targets': obs[ix['high_actor_targets']],
    }
