"""Training on a sharded dataset's shards in rotation (train.py --shard-rotation N), for
datasets larger than device memory.

The index's shards form groups of `shard_group` consecutive shards. One group trains at a
time; every N updates the run moves on to the next group, in index order, cycling. While
a group trains, a background thread reads the next one from disk (its checksums checked),
pads it and copies it to every device, so at a switch it is already there: two groups are
device-resident at most (the one that trains and the next). The copy of a group starts
once the calls on the group before it are done, which keeps that bound while the host
queues calls ahead of the device.

Every group is padded to the largest group's size (`data.pad_transitions`: `valid` rows
of data, the padding never sampled), so one compiled program (`Trainer.run_rotation`)
trains on every group. The agents see batches as without rotation.

The position (group, updates done on it) follows from the update count; it is saved with
every checkpoint (`Plan.metadata`) and checked on resume against the schedule and the
dataset, so a resumed run continues on the same group at the same update.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time

import jax

from mjx_gcrl import config, data, datafiles, sharding
from mjx_gcrl.datafiles import DatasetError


@dataclasses.dataclass(frozen=True)
class Position:
    group: int
    """The shard group that trains."""
    into: int
    """Updates done on it since it took over."""


@dataclasses.dataclass(frozen=True)
class Plan:
    """A rotation of a shard index, from the index alone (nothing is read but the index)."""

    path: str
    sha256: str
    """The index's checksum of the dataset's contents."""
    groups: tuple
    """Per group, its shards (`datafiles.read_index` entries)."""
    sizes: tuple[int, ...]
    """Transitions per group."""
    updates: int
    """Updates per group before the next takes over."""
    shard_group: int
    obs_dim: int
    act_dim: int

    @property
    def padded(self) -> int:
        """Transitions of every group on the device (the largest group's)."""
        return max(self.sizes)

    @property
    def resident(self) -> int:
        """Groups on the device at a time: the one that trains and the next."""
        return min(2, len(self.groups))

    def position(self, step: int) -> Position:
        return Position((step // self.updates) % len(self.groups), step % self.updates)

    def advance(self, pos: Position, steps: int) -> Position:
        into = pos.into + steps
        if into < self.updates:
            return Position(pos.group, into)
        return Position((pos.group + 1) % len(self.groups), 0)

    def metadata(self, pos: Position) -> dict:
        """What a checkpoint records of the rotation."""
        return dict(rotation=dict(group=pos.group, into=pos.into, groups=len(self.groups), updates=self.updates,
                                  shard_group=self.shard_group, sha256=self.sha256))

    def resume(self, metadata: dict, step: int) -> Position:
        """The position saved with the checkpoint at `step`; raises ValueError if the
        checkpoint has none, or was made with another rotation or dataset."""
        saved = metadata.get('rotation')
        if saved is None:
            raise ValueError(f'the checkpoint at step {step} holds no shard rotation position (it was written without '
                             '--shard-rotation); resume it with the settings it was trained with')
        want = self.metadata(self.position(step))['rotation']
        diff = [f'{k}: {saved.get(k)!r} there, {want[k]!r} here' for k in want if saved.get(k) != want[k]]
        if diff:
            raise ValueError(f'the checkpoint at step {step} was trained on another rotation ({"; ".join(diff)}): the '
                             f'dataset {self.path} or the rotation settings changed since')
        return Position(saved['group'], saved['into'])

    def host_group(self, g: int, verify: bool = True) -> dict:
        """Group g's Dataset fields (numpy, unpadded), read from its shards."""
        return data.shards_transitions(list(self.groups[g]), verify)

    def check_fits(self, device_bytes: int | None) -> None:
        """Refuses (DatasetError) resident groups that do not fit a device (data.check_fits_device)."""
        data.check_fits_device(
            self.padded, self.obs_dim, self.act_dim, device_bytes, f'{self.path} under --shard-rotation',
            copies=self.resident, remedy=f'Hold fewer shards per group (--shard-group, now {self.shard_group}), '
            'collect smaller shards (collect.py --chunk-episodes), or use a device with more memory.')

    def describe(self) -> str:
        per = data.bytes_per_transition(self.obs_dim, self.act_dim)
        return (f'{len(self.groups)} group(s) of {self.shard_group} shard(s), {min(self.sizes):,}-{self.padded:,} '
                f'transitions (padded to {self.padded:,}), {self.updates} updates each; {self.resident} on each '
                f'device at a time: {self.resident * self.padded * per / 2 ** 30:.2f} GiB')


def make_plan(path, cfg: config.TrainConfig) -> Plan:
    """The rotation of cfg over the dataset at `path`; refuses (DatasetError) a file that is
    not a shard index, before anything is loaded."""
    if not datafiles.is_index(path):
        raise DatasetError(f'--shard-rotation trains on the shards of a sharded dataset, and {path} is a single '
                           f'.npz. Write it as shards (python collect.py --shard DIR/{cfg.env}, or collect it with '
                           f'--output shards; collect.py --merge makes the .npz again), or train without --shard-rotation.')
    index = datafiles.read_index(path)
    datafiles.check_shard_headers(index)
    shards, g = index['shards'], cfg.shard_group
    groups = tuple(tuple(shards[i:i + g]) for i in range(0, len(shards), g))
    shapes = index['shapes']
    return Plan(path=str(path), sha256=index['sha256'], groups=groups,
                sizes=tuple(sum(s['rows'] - s['episodes'] for s in grp) for grp in groups),
                updates=config.rotation_updates(cfg), shard_group=g, obs_dim=int(shapes['observations'][-1]),
                act_dim=int(shapes['actions'][-1]))


class ShardRotation:
    """The device side of a Plan for one run: groups copied ahead, calls dispatched in turn.

    `tr` is the run's Trainer (its mesh, `rotation_steps` and `run_rotation`); `step` and
    `pos` say where the run starts."""

    def __init__(self, plan: Plan, tr, train_steps: int, step: int, pos: Position, log=print):
        if tr.chunk % tr.rotation_steps:
            raise ValueError(f'a chunk of {tr.chunk} updates is not whole calls of {tr.rotation_steps}')
        self.plan, self.tr, self.train_steps, self.log = plan, tr, train_steps, log
        self.calls = tr.chunk // tr.rotation_steps
        self._started = False
        self.loads: list[int] = []
        """The groups copied to the device, in order."""
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix='shard-rotation')
        self._resident: dict[int, concurrent.futures.Future] = {}
        self._keep(pos, step, after=None)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._resident.clear()

    def geometry(self, template: bool = False):
        """The Eikonal geometry over every group's observations (each read once), as a whole
        dataset gives it; `template`: from one group (a checkpoint's values replace it)."""
        if not self.tr.agent_cfg.eikonal.needs_geometry:
            return None
        parts = [self.tr.geometry(data.Dataset(**self.plan.host_group(g)))
                 for g in range(1 if template else len(self.plan.groups))]
        return parts[0].replace(d_min=min(p.d_min for p in parts), d_max=max(p.d_max for p in parts))

    def _load(self, g: int, after) -> data.Dataset:
        """Group g on every device (runs in the thread). `after`: an output of the last call
        on a group this one replaces; the copy waits for it, so that group's memory is free."""
        t = data.pad_transitions(self.plan.host_group(g), self.plan.padded)
        if after is not None:
            jax.block_until_ready(after)
        return jax.block_until_ready(sharding.put_replicated(data.Dataset(**t), self.tr.mesh))

    def _keep(self, pos: Position, step: int, after) -> None:
        """`pos.group` trains from update `step`: keep it and the group after it (those the run
        reaches) on the device, drop the rest, and start copying what is missing."""
        nxt = (pos.group + 1) % len(self.plan.groups)
        keep = [] if step >= self.train_steps else [pos.group] + (
            [nxt] if step + self.plan.updates - pos.into < self.train_steps else [])
        for g in [g for g in self._resident if g not in keep]:
            del self._resident[g]
        for g in keep:
            if g not in self._resident:
                self.loads.append(g)
                self._resident[g] = self._pool.submit(self._load, g, after)

    def dataset(self, g: int, queued=None) -> data.Dataset:
        """Group g on the device, waiting (interruptibly) for its copy if it is not done.
        `queued`: an output of the last call dispatched; if it is computed by the time the
        group arrives, the device waited for the group, which is logged."""
        if g not in self._resident:  # not copied ahead (the schedule always is)
            self.loads.append(g)
            self._resident[g] = self._pool.submit(self._load, g, queued)
        fut = self._resident[g]
        if not fut.done():
            t0 = time.perf_counter()
            while not fut.done():
                time.sleep(0.005)  # Ctrl-C and SIGTERM get through
            if self._started and (queued is None or queued.is_ready()):  # every run waits for its first group
                self.log(f'shard rotation: the device waited up to {time.perf_counter() - t0:.1f} s for group {g}: '
                         f'reading and copying a group took longer than {self.plan.updates} updates')
        self._started = True
        return fut.result()

    def run_chunk(self, states, pos: Position, step: int):
        """One chunk (tr.chunk updates) as `calls` compiled calls, each on the group of its
        position, dispatched without waiting; returns (states, metrics, position after it).
        The metrics are the chunk's means (`nonfinite` its count), as run_chunk gives them."""
        ms, queued = [], None
        for _ in range(self.calls):
            states, m = self.tr.run_rotation(states, self.dataset(pos.group, queued))
            queued = jax.tree.leaves(states)[0]
            ms.append(m)
            step += self.tr.rotation_steps
            new = self.plan.advance(pos, self.tr.rotation_steps)
            if new.group != pos.group:
                self._keep(new, step, after=queued)
            pos = new
        if len(ms) == 1:
            return states, ms[0], pos
        metrics = jax.tree.map(lambda *xs: sum(xs) / len(xs), *ms)
        metrics['nonfinite'] = sum(m['nonfinite'] for m in ms)
        return states, metrics, pos
