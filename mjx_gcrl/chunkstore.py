"""A collection's finished chunks on disk, so an interrupted one resumes where it stopped.

A collection in progress is a directory `STEM.partial/` beside where its files will go:

- `manifest.json`: what is collected (the recipe, seed, sizes, chunk size, key scheme),
  written once; a resume must ask for the same, or it is refused;
- `chunk-00000.npz`, `chunk-00001.npz`, ...: each a finished chunk of whole episodes in
  OGBench's layout, written atomically (`datafiles.save_npz`), then `chunk-00000.sha256`, the
  checksum of its contents (`datafiles.checksum`).

A chunk counts as done only when both files exist, its arrays load and validate with the
expected number of rows, and its checksum matches: a truncated, corrupt or unfinished
chunk is removed and collected again, never used.

`finish_npz` and `finish_shards` then turn the chunks into a split's final files: one
`.npz` written a member at a time, or shards (the chunks themselves, hard-linked where a
chunk lies whole in the split) with their index.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from mjx_gcrl import datafiles


class PartialMismatch(ValueError):
    """A partial collection on disk was started with other settings than those asked for."""


def partial_dir(out_dir: str | os.PathLike, stem: str) -> Path:
    return Path(out_dir) / f'{stem}.partial'


def read_manifest(directory: str | os.PathLike) -> dict | None:
    path = Path(directory) / 'manifest.json'
    if not path.is_file():
        return None
    with open(path) as f:
        return json.load(f)


def _diff(old: dict, new: dict, prefix: str = '') -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _diff(a, b, f'{prefix}{k}.')
        elif a != b:
            out.append(f'{prefix}{k}: {a!r} there, {b!r} asked')
    return out


class ChunkStore:
    """The chunk files of one partial collection (see the module docstring)."""

    def __init__(self, directory: str | os.PathLike, manifest: dict):
        """Opens `directory`, creating it with `manifest`, or checking that the manifest
        already there is the same (PartialMismatch says which fields differ)."""
        self.dir = Path(directory)
        self.manifest = manifest
        old = read_manifest(self.dir)
        if old is not None and old != manifest:
            raise PartialMismatch(
                f'{self.dir} holds a partial collection with other settings ({"; ".join(_diff(old, manifest))}). '
                f'Continue it with `python collect.py --resume {self.dir.parent / manifest["name"]}`, '
                f'or delete {self.dir} (or pass --fresh) to start over.')
        if old is None:
            self.dir.mkdir(parents=True, exist_ok=True)
            datafiles.atomic_write(self.dir / 'manifest.json', json.dumps(manifest, indent=1))

    def npz(self, c: int) -> Path:
        return self.dir / f'chunk-{c:05d}.npz'

    def _sha(self, c: int) -> Path:
        return self.dir / f'chunk-{c:05d}.sha256'

    def sha(self, c: int) -> str:
        return self._sha(c).read_text().strip()

    def put(self, c: int, arrays: dict) -> str:
        """Writes chunk c (the .npz, then its checksum); returns the checksum."""
        digest = datafiles.checksum(arrays)
        datafiles.save_npz(self.npz(c), arrays)
        datafiles.atomic_write(self._sha(c), digest + '\n')
        return digest

    def check(self, c: int, rows: int) -> str | None:
        """None if chunk c is done (see the module docstring), else why not."""
        if not self.npz(c).is_file():
            return 'missing'
        if not self._sha(c).is_file():
            return 'no checksum (interrupted while writing)'
        try:
            arrays = datafiles.load_npz(self.npz(c))
        except datafiles.DatasetError as e:
            return f'unreadable ({e})'
        if len(arrays['terminals']) != rows:
            return f'{len(arrays["terminals"])} rows, not {rows}'
        if datafiles.checksum(arrays) != self.sha(c):
            return 'checksum mismatch'
        return None

    def done(self, num_chunks: int, rows: int, log=print) -> list[int]:
        """The chunks already done; removes every other chunk's files and any temp file."""
        for tmp in self.dir.glob('.*.tmp*'):
            tmp.unlink(missing_ok=True)
        ok = []
        for c in range(num_chunks):
            why = self.check(c, rows)
            if why is None:
                ok.append(c)
                continue
            if why != 'missing':
                log(f'{self.npz(c)}: {why}; collecting it again')
            self.npz(c).unlink(missing_ok=True)
            self._sha(c).unlink(missing_ok=True)
        return ok

    def pieces(self, start: int, stop: int, chunk_rows: int) -> list[tuple[Path, int, int]]:
        """Rows [start, stop) of the concatenated chunks as (chunk file, first row, end row)."""
        out = []
        while start < stop:
            c, r = divmod(start, chunk_rows)
            end = min(chunk_rows, r + stop - start)
            out.append((self.npz(c), r, end))
            start += end - r
        return out

    def remove(self) -> None:
        shutil.rmtree(self.dir)


def finish_npz(store: ChunkStore, rows: tuple[int, int], chunk_rows: int, path: Path) -> str:
    """Rows [start, stop) of the chunks as one .npz at `path`; returns its checksum."""
    return datafiles.save_npz_concat(path, store.pieces(*rows, chunk_rows))


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        with open(src, 'rb') as s, datafiles.atomic_file(dst) as d:
            shutil.copyfileobj(s, d)


def finish_shards(store: ChunkStore, rows: tuple[int, int], chunk_rows: int, episode_rows: int,
                  shard_dir: Path, split: str, index_path: Path, index: dict) -> dict:
    """Rows [start, stop) of the chunks as shards `shard_dir/SPLIT-00000.npz`, ... (a chunk
    that lies whole in the range is hard-linked, the others' rows written), and their index
    at `index_path` (`index` gives its name and shapes). Returns the index."""
    shard_dir.mkdir(parents=True, exist_ok=True)
    for old in shard_dir.glob(f'{split}-*.npz'):
        old.unlink()
    shards = []
    for k, (src, a, b) in enumerate(store.pieces(*rows, chunk_rows)):
        dst = shard_dir / f'{split}-{k:05d}.npz'
        if (a, b) == (0, chunk_rows):
            _link_or_copy(src, dst)
            digest = store.sha(int(src.stem.split('-')[1]))
        else:
            digest = datafiles.save_npz_concat(dst, [(src, a, b)])
        shards.append(dict(file=os.path.relpath(dst, index_path.parent), episodes=(b - a) // episode_rows,
                           rows=b - a, sha256=digest))
    total = rows[1] - rows[0]
    index = dict(index, split=split, episodes=total // episode_rows, rows=total,
                 sha256=datafiles.concat_checksum(store.pieces(*rows, chunk_rows)), shards=shards)
    datafiles.write_index(index_path, index)
    return index
