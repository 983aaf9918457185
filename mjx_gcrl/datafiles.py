"""OGBench dataset files on the host: validation, .npz files written atomically (and a member
at a time), checksums, and shard indexes; `atomic_file`, the project's one way to write a
file atomically.

File layout (OGBench's): one `.npz` per split, `NAME.npz` and `NAME-val.npz`, holding

- `observations [N, obs_dim]` float, `actions [N, act_dim]` float,
- `terminals [N]` bool (or 0/1), True on the last step of each episode,
- optionally `qpos [N, nq]`, `qvel [N, nv]` float: the simulator state before the step.

A dataset too large for one `.npz` is a list of shards (each an OGBench `.npz` of whole
episodes) named by a small index, `NAME.index.json` (and `NAME-val.index.json`):
`index_transitions` reads an index as the one dataset its shards make in order, and
`merge_shards` writes them into the single `.npz` that OGBench's loader reads.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pickle
import secrets
import zipfile
import zlib
from pathlib import Path
from typing import Mapping

import numpy as np

REQUIRED_KEYS = ('observations', 'actions', 'terminals')
OPTIONAL_KEYS = ('qpos', 'qvel')
"""Checked when present: OGBench files carry them, but transitions do not need them."""
_FLOAT_KEYS = ('observations', 'actions', 'qpos', 'qvel')


class DatasetError(ValueError):
    """A dataset file or array dict that cannot be used; the message says why and what to do."""


# ----------------------------------------------------------------------------------------
# Host side: validation and .npz IO


def dataset_name(path: str | os.PathLike) -> str:
    """`.../pointmaze-medium-navigate-v0-val.npz` -> `pointmaze-medium-navigate-v0`.

    Both splits come from one collection run, so the remedy names the dataset, not the split;
    a shard (`NAME.shards/train-00000.npz`) names its dataset too.
    """
    if Path(path).parent.name.endswith('.shards'):
        return Path(path).parent.name[:-len('.shards')]
    name = Path(path).name
    if name.endswith('.npz'):
        name = name[:-len('.npz')]
    if name.endswith('-val'):
        name = name[:-len('-val')]
    return name


def _collect_hint(path) -> str:
    return f'Regenerate it with `python collect.py --dataset {dataset_name(path)}`.'


def _check_keys(arrays: Mapping[str, np.ndarray]) -> None:
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise DatasetError(f'missing key(s) {missing}; found {sorted(arrays)}. '
                           f'An OGBench dataset needs {list(REQUIRED_KEYS)}.')


def _check_shapes(arrays: Mapping[str, np.ndarray]) -> int:
    """Returns N, the number of stored steps."""
    ndims = {'observations': 2, 'actions': 2, 'terminals': 1, 'qpos': 2, 'qvel': 2}
    present = [k for k in REQUIRED_KEYS + OPTIONAL_KEYS if k in arrays]
    for k in present:
        if arrays[k].ndim != ndims[k]:
            raise DatasetError(f'{k!r} has shape {arrays[k].shape} ({arrays[k].ndim}-d); '
                               f'expected {ndims[k]}-d ([N{", dim" if ndims[k] == 2 else ""}]).')
    lengths = {k: arrays[k].shape[0] for k in present}
    if len(set(lengths.values())) > 1:
        raise DatasetError(f'arrays have mismatched lengths {lengths}; every key needs one '
                           'row per stored step.')
    n = lengths['terminals']
    if n == 0:
        raise DatasetError('the dataset has no rows.')
    return n


def _check_dtypes(arrays: Mapping[str, np.ndarray]) -> None:
    for k in _FLOAT_KEYS:
        if k in arrays and not np.issubdtype(arrays[k].dtype, np.floating):
            raise DatasetError(f'{k!r} has dtype {arrays[k].dtype}; expected a floating dtype '
                               '(float32).')
    t = arrays['terminals']
    if t.dtype == np.bool_:
        return
    if not (np.issubdtype(t.dtype, np.integer) or np.issubdtype(t.dtype, np.floating)):
        raise DatasetError(f"'terminals' has dtype {t.dtype}; expected bool (or 0/1 numbers).")
    bad = ~((t == 0) | (t == 1))
    if bad.any():
        rows = np.flatnonzero(bad)
        raise DatasetError(f"'terminals' must be bool or 0/1, but {rows.size} row(s) hold other "
                           f'values (first: row {rows[0]} = {t[rows[0]].item()!r}).')


def _check_finite(arrays: Mapping[str, np.ndarray]) -> None:
    for k in _FLOAT_KEYS:
        if k not in arrays:
            continue
        bad_rows = ~np.isfinite(arrays[k]).all(axis=1)
        if bad_rows.any():
            rows = np.flatnonzero(bad_rows)
            raise DatasetError(f'{k!r} has non-finite values (NaN/inf) in {rows.size} of '
                               f'{bad_rows.size} rows (first: row {rows[0]}).')


def episode_bounds(terminals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first, last) row of each episode, an episode ending at each terminal (a validated
    file's last row is one)."""
    ends = np.flatnonzero(np.asarray(terminals).astype(bool))
    return np.concatenate([[0], ends[:-1] + 1]).astype(ends.dtype), ends


def _check_episodes(terminals: np.ndarray) -> None:
    term = terminals.astype(bool)
    if not term[-1]:
        raise DatasetError(f"the last 'terminals' entry (row {term.size - 1}) is not True: the "
                           'final episode is cut off (the file is incomplete).')
    starts, ends = episode_bounds(term)
    short = np.flatnonzero(ends - starts + 1 < 2)
    if short.size:
        e = short[0]
        raise DatasetError(f'{short.size} episode(s) have fewer than 2 steps (first: episode {e}, '
                           f'rows {starts[e]}..{ends[e]}); an episode needs at least one '
                           'transition plus its final observation.')


def validate(arrays: Mapping[str, np.ndarray]) -> None:
    """Raises DatasetError unless `arrays` is a well-formed OGBench dataset (extra keys are ok)."""
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    _check_keys(arrays)
    _check_shapes(arrays)
    _check_dtypes(arrays)
    _check_finite(arrays)
    _check_episodes(arrays['terminals'])


def save_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], *,
             check: bool = True, compress: bool = False) -> None:
    """Writes `arrays` to exactly `path`, atomically: readers see the old file or the new one.

    With `check`, the arrays are validated first, so a broken collection run fails now
    rather than at load time. A crash mid-write leaves the old file and no temp file.
    """
    if check:
        validate(arrays)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A file object, not a name: np.savez would append '.npz' to names without it.
    with atomic_file(path) as f:
        (np.savez_compressed if compress else np.savez)(f, **arrays)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, mode: str = 'wb'):
    """An open file (`mode` 'wb' or 'w') that becomes exactly `path` on a clean exit, so
    readers see the old file or the new one, never a part.

    It is a temp file in the same directory (os.replace is then a rename on one filesystem,
    atomic; the leading dot keeps it out of globs such as `*.npz`), flushed and fsynced,
    renamed onto `path`, then the directory fsynced. If the body raises, the temp file is
    removed and any file at `path` is left as it was.
    """
    if mode not in ('wb', 'w'):
        raise ValueError(f"atomic_file writes a whole file: mode 'wb' or 'w', not {mode!r}")
    path = Path(path)
    tmp = path.parent / f'.{path.name}.{secrets.token_hex(6)}.tmp'
    # os.open applies the umask, unlike tempfile's 0600, so the final file has normal modes.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write(path: str | os.PathLike, content: str | bytes) -> None:
    """Writes `content` (text or bytes) to exactly `path` with `atomic_file`."""
    with atomic_file(path, 'w' if isinstance(content, str) else 'wb') as f:
        f.write(content)


def _fsync_dir(directory: Path) -> None:
    # Makes the rename itself durable; not every platform lets one open a directory.
    try:
        dfd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


_READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError,
                pickle.UnpicklingError, KeyError)


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Reads and validates an OGBench .npz; raises DatasetError saying what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f'dataset file {str(path)!r} does not exist. Create it with '
                           f'`python collect.py --dataset {dataset_name(path)}`.')
    try:
        # allow_pickle=False: a dataset never needs object arrays, and unpickling runs code.
        f = np.load(path, allow_pickle=False)
        if not isinstance(f, np.lib.npyio.NpzFile):
            raise ValueError('it is a single .npy array, not an .npz archive')
        with f:
            # Reading every member now surfaces truncation here, not at first use.
            arrays = {k: f[k] for k in f.files}
    except _READ_ERRORS as e:
        raise DatasetError(f'cannot read {str(path)!r} as an .npz archive (truncated or '
                           f'corrupt?): {type(e).__name__}: {e}. {_collect_hint(path)}') from e
    try:
        validate(arrays)
    except DatasetError as e:
        raise DatasetError(f'{str(path)!r}: {e} {_collect_hint(path)}') from None
    return arrays


# ----------------------------------------------------------------------------------------
# Device side: the Dataset pytree


# ----------------------------------------------------------------------------------------
# Host side: checksums, .npz files written a member at a time, shard indexes

INDEX_SUFFIX = '.index.json'
INDEX_FORMAT = 'mjx_gcrl-shards-1'


def checksum(arrays: Mapping[str, np.ndarray]) -> str:
    """sha256 of the contents: each key (sorted) and its array's C-order bytes. The same for
    an .npz and for its rows split over shards (`save_npz_concat` computes it while writing)."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        h.update(k.encode())
        h.update(np.ascontiguousarray(arrays[k]).tobytes())
    return h.hexdigest()


def npz_members(path: str | os.PathLike) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """{key: (shape, dtype)} of an .npz, read from the members' headers (no array data)."""
    out = {}
    with zipfile.ZipFile(path) as z:
        for name in z.namelist():
            with z.open(name) as f:
                read = (np.lib.format.read_array_header_1_0 if np.lib.format.read_magic(f) == (1, 0)
                        else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read(f)
            out[name[:-len('.npy')] if name.endswith('.npy') else name] = (tuple(shape), dtype)
    return out


def _stream_members(parts, member=None) -> str:
    """The running `checksum` of the row-wise concatenation of `parts`, key by key (sorted),
    reading one member of one part at a time; with `member(key, shape, dtype)`, a context
    that receives each key's bytes in order, they are written there too."""
    members = npz_members(parts[0][0])
    rows = sum(stop - start for _, start, stop in parts)
    h = hashlib.sha256()
    for key in sorted(members):
        shape, dtype = members[key]
        h.update(key.encode())
        with (member(key, (rows, *shape[1:]), dtype) if member else contextlib.nullcontext()) as out:
            for src, start, stop in parts:
                with np.load(src, allow_pickle=False) as z:
                    a = np.ascontiguousarray(z[key][start:stop], dtype=dtype)
                if a.shape[1:] != shape[1:]:
                    raise DatasetError(f'{src}: {key!r} rows have shape {a.shape[1:]}, the first part\'s {shape[1:]}')
                h.update(a.data)
                out and out.write(a.data)
    return h.hexdigest()


def concat_checksum(parts: list[tuple[str | os.PathLike, int, int]]) -> str:
    """`checksum` of rows [start, stop) of each part (an .npz path) one after the other,
    reading one member of one part at a time."""
    return _stream_members(parts)


def save_npz_concat(path: str | os.PathLike, parts: list[tuple[str | os.PathLike, int, int]]) -> str:
    """Writes rows [start, stop) of each part (an .npz path) one after the other into one
    uncompressed .npz at exactly `path`, atomically as `save_npz` does. One member of one
    part is in host memory at a time, so the file may exceed host memory. Returns the
    contents' `checksum` (the parts are not validated again: they were when written)."""
    path = Path(path)
    if not parts:
        raise ValueError(f'{path}: nothing to write (no parts)')
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as f:
        with zipfile.ZipFile(f, 'w', zipfile.ZIP_STORED, allowZip64=True) as z:
            @contextlib.contextmanager
            def member(key, shape, dtype):
                with z.open(key + '.npy', 'w', force_zip64=True) as m:
                    np.lib.format.write_array_header_2_0(m, dict(
                        descr=np.lib.format.dtype_to_descr(dtype), fortran_order=False, shape=shape))
                    yield m
            digest = _stream_members(parts, member)
    return digest


def is_index(path: str | os.PathLike) -> bool:
    return str(path).endswith(INDEX_SUFFIX)


def write_index(path: str | os.PathLike, index: dict) -> None:
    """Writes a shard index atomically. `index`: name, split, episodes, rows, sha256 (of the
    merged contents), shapes, and shards: [{file (relative to the index's directory),
    episodes, rows, sha256}] in row order."""
    with atomic_file(path, 'w') as f:
        json.dump(dict(format=INDEX_FORMAT, **index), f, indent=1)


def read_index(path: str | os.PathLike) -> dict:
    """A shard index, with each shard's `path` resolved; raises DatasetError if the index is
    unreadable, of another format, or a shard is missing."""
    path = Path(path)
    try:
        with open(path) as f:
            index = json.load(f)
    except (OSError, ValueError) as e:
        raise DatasetError(f'cannot read the shard index {str(path)!r}: {type(e).__name__}: {e}. '
                           f'{_collect_hint(path)}') from e
    if not isinstance(index, dict) or index.get('format') != INDEX_FORMAT:
        raise DatasetError(f'{str(path)!r} is not a shard index of format {INDEX_FORMAT!r}')
    for shard in index['shards']:
        shard['path'] = path.parent / shard['file']
        if not shard['path'].is_file():
            raise DatasetError(f'{str(path)!r} lists the shard {shard["file"]!r}, which does not exist. '
                               f'{_collect_hint(path)}')
    return index


def check_shard_headers(index: dict) -> None:
    """Every shard of a `read_index` index readable, with the rows and the row shapes its
    index says, from the members' headers alone (no array data): a truncated or replaced
    shard is refused before training starts, not when its turn comes. Its contents are
    checked against its checksum when it loads (`load_shard`)."""
    want = {k: tuple(v[1:]) for k, v in index['shapes'].items()}
    for shard in index['shards']:
        try:
            members = npz_members(shard['path'])
        except _READ_ERRORS as e:
            raise DatasetError(f'{str(shard["path"])!r} cannot be read ({type(e).__name__}: {e}): truncated or '
                               f'not an .npz. {_collect_hint(shard["path"])}') from e
        for key, row_shape in want.items():
            got = members.get(key)
            if got is None or got[0][:1] != (shard['rows'],) or tuple(got[0][1:]) != row_shape:
                raise DatasetError(f'{str(shard["path"])!r}: {key!r} is {got[0] if got else "missing"}, its index says '
                                   f'({shard["rows"]}, {", ".join(map(str, row_shape))}). '
                                   f'{_collect_hint(shard["path"])}')


def _index_name(path) -> str:
    name = Path(path).name
    return name[:-len(INDEX_SUFFIX)] + '.npz' if name.endswith(INDEX_SUFFIX) else name


def load_shard(shard: dict, verify: bool = True) -> dict[str, np.ndarray]:
    """One shard of a `read_index` index, validated, its checksum checked with `verify`."""
    arrays = load_npz(shard['path'])
    if len(arrays['terminals']) != shard['rows']:
        raise DatasetError(f'{str(shard["path"])!r} has {len(arrays["terminals"])} rows; its index says '
                           f'{shard["rows"]}. {_collect_hint(shard["path"])}')
    if verify and checksum(arrays) != shard['sha256']:
        raise DatasetError(f'{str(shard["path"])!r}: the contents do not match the checksum in its index '
                           f'(corrupt?). {_collect_hint(shard["path"])}')
    return arrays


def merge_shards(index_path: str | os.PathLike, out_path: str | os.PathLike | None = None) -> Path:
    """The shards of an index as one OGBench .npz (default: beside the index, NAME.npz for
    NAME.index.json), written a member at a time; its checksum is checked against the index."""
    index = read_index(index_path)
    out = Path(out_path) if out_path else Path(index_path).parent / _index_name(index_path)
    got = save_npz_concat(out, [(s['path'], 0, s['rows']) for s in index['shards']])
    if got != index['sha256']:
        out.unlink(missing_ok=True)
        raise DatasetError(f'merging {str(index_path)!r} gave contents of checksum {got[:12]}..., not the '
                           f'index\'s {index["sha256"][:12]}...: a shard changed since it was written')
    return out


def split_npz(npz_path: str | os.PathLike, shard_episodes: int) -> Path:
    """An OGBench .npz (ours or any in its format) as shards of `shard_episodes` whole episodes
    each (the last may hold fewer), the reverse of `merge_shards`: NAME.npz becomes
    NAME.shards/train-00000.npz, ... and NAME.index.json; NAME-val.npz becomes
    NAME.shards/val-*.npz and NAME-val.index.json. The file is validated first and read
    whole (a file larger than host memory is collected as shards instead); the index's
    checksum is the file's contents'. Returns the index path."""
    if shard_episodes < 1:
        raise ValueError(f'shard_episodes must be at least 1, not {shard_episodes}')
    path = Path(npz_path)
    arrays = load_npz(path)
    stem, split = (path.name[:-len('-val.npz')], 'val') if path.name.endswith('-val.npz') else (path.name[:-4], 'train')
    shard_dir = path.parent / f'{stem}.shards'
    shard_dir.mkdir(exist_ok=True)
    for old in shard_dir.glob(f'{split}-*.npz'):
        old.unlink()
    ends = np.flatnonzero(arrays['terminals']) + 1
    cuts = [0] + [int(ends[min(k + shard_episodes, len(ends)) - 1]) for k in range(0, len(ends), shard_episodes)]
    shards = []
    for k, (lo, hi) in enumerate(zip(cuts[:-1], cuts[1:])):
        part = {key: v[lo:hi] for key, v in arrays.items()}
        dst = shard_dir / f'{split}-{k:05d}.npz'
        save_npz(dst, part)
        shards.append(dict(file=os.path.relpath(dst, path.parent), episodes=int(part['terminals'].sum()),
                           rows=hi - lo, sha256=checksum(part)))
    index_path = path.parent / f'{path.name[:-4]}{INDEX_SUFFIX}'
    write_index(index_path, dict(name=stem, split=split, episodes=len(ends), rows=int(ends[-1]), sha256=checksum(arrays),
                                 shapes={key: list(v.shape) for key, v in arrays.items()}, shards=shards))
    return index_path


def dataset_size(path: str | os.PathLike) -> dict[str, int]:
    """rows, transitions, obs_dim and act_dim of an .npz or an index, without reading the
    observations (an .npz's terminals are read to count its episodes)."""
    if is_index(path):
        index = read_index(path)
        rows, episodes = index['rows'], index['episodes']
        shapes = index['shapes']
        obs_dim, act_dim = shapes['observations'][-1], shapes['actions'][-1]
    else:
        if not Path(path).is_file():
            raise DatasetError(f'dataset file {str(path)!r} does not exist. {_collect_hint(path)}')
        members = npz_members(path)
        rows = members['terminals'][0][0]
        obs_dim, act_dim = members['observations'][0][-1], members['actions'][0][-1]
        with np.load(path, allow_pickle=False) as f:
            episodes = int(np.count_nonzero(f['terminals']))
    return dict(rows=int(rows), transitions=int(rows - episodes), obs_dim=int(obs_dim), act_dim=int(act_dim))
