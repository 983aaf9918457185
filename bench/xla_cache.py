"""Carry JAX's persistent compilation cache from one device machine to a fresh one.

A device machine keeps its cache only while it stays warm; a fresh machine compiles
every program again (60-95 s per ledger job on an H100). The device tool brings back files of
16 MiB at most and sends a working tree of 64 MiB at most, so the newest entries go back as one
tar file, and the next call unpacks the tars it was sent:

  python bench/xla_cache.py pack /tmp/mjx_gcrl_xla_cache $OUT/xla_cache.tar [--max-mib 15]
  python bench/xla_cache.py unpack .xla_cache /tmp/mjx_gcrl_xla_cache

An entry's key hashes the program, the compile options, the device kind and the jax, jaxlib
and CUDA versions, so an entry from another card or image is never loaded: it only takes
room. The compile options name the cache's own path (XLA's autotune cache sits inside it), so
an entry loads only from a cache at the path it was made in: bench/run_all.sh keeps the cache
at one path on every machine (/tmp/mjx_gcrl_xla_cache), packs it with XLA_CACHE_BACK=1 and
unpacks a carried .xla_cache/.
"""

from __future__ import annotations

import argparse
import os
import sys
import tarfile

CACHE_SUFFIX = '-cache'  # jax's file of one compiled program; '-atime' beside it when eviction is on


def entries(cache_dir: str) -> list[tuple[str, list[str], int, float]]:
    """(key, its files, their bytes, newest mtime) of every complete entry, newest first."""
    names = set(os.listdir(cache_dir)) if os.path.isdir(cache_dir) else set()
    found = []
    for name in names:
        if not name.endswith(CACHE_SUFFIX):
            continue
        key = name[:-len(CACHE_SUFFIX)]
        files = [f for f in (name, key + '-atime') if f in names]
        paths = [os.path.join(cache_dir, f) for f in files]
        found.append((key, files, sum(os.path.getsize(p) for p in paths), max(os.path.getmtime(p) for p in paths)))
    return sorted(found, key=lambda e: (-e[3], e[0]))


def pack(cache_dir: str, out_tar: str, max_bytes: int) -> tuple[int, int, int]:
    """Writes the newest entries whose bytes fit max_bytes together into out_tar (atomically);
    returns (entries packed, their bytes, entries left out)."""
    chosen, total, left = [], 0, 0
    for _, files, size, _ in entries(cache_dir):
        if total + size > max_bytes:
            left += 1
            continue
        chosen.append(files)
        total += size
    tmp = out_tar + '.tmp'
    with tarfile.open(tmp, 'w') as tar:
        for files in chosen:
            for f in files:
                tar.add(os.path.join(cache_dir, f), arcname=f)
    os.replace(tmp, out_tar)
    return len(chosen), total, left


def unpack(src: str, cache_dir: str) -> tuple[int, int]:
    """Extracts every *.tar of the folder src into cache_dir, keeping the entries already
    there; returns (files added, files already present)."""
    tars = sorted(os.path.join(src, f) for f in os.listdir(src) if f.endswith('.tar'))
    os.makedirs(cache_dir, exist_ok=True)
    added = kept = 0
    for path in tars:
        with tarfile.open(path) as tar:
            for member in tar.getmembers():
                name = os.path.basename(member.name)
                if not member.isfile() or name != member.name or not (
                        name.endswith(CACHE_SUFFIX) or name.endswith('-atime')):
                    raise SystemExit(f'{path}: {member.name!r} is not a jax cache entry; nothing more unpacked')
                if os.path.exists(os.path.join(cache_dir, name)):
                    kept += 1
                    continue
                tar.extract(member, cache_dir, filter='data')
                added += 1
    return added, kept


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest='cmd', required=True)
    pk = sub.add_parser('pack', help='the newest entries of CACHE_DIR into one tar')
    pk.add_argument('cache_dir')
    pk.add_argument('out_tar')
    pk.add_argument('--max-mib', type=float, default=15.0, help='at most this many MiB of entries (the device '
                    'tool brings back files of 16 MiB at most)')
    up = sub.add_parser('unpack', help="every tar of SRC into CACHE_DIR, keeping the entries it has")
    up.add_argument('src')
    up.add_argument('cache_dir')
    a = p.parse_args(argv)
    if a.cmd == 'pack':
        if not os.path.isdir(a.cache_dir):
            print(f'xla_cache: no cache at {a.cache_dir}; nothing packed', file=sys.stderr)
            return 0
        n, size, left = pack(a.cache_dir, a.out_tar, int(a.max_mib * 2 ** 20))
        print(f'xla_cache: packed {n} entries ({size / 2 ** 20:.1f} MiB) into {a.out_tar}'
              + (f'; {left} older or larger ones left out (--max-mib {a.max_mib:g})' if left else ''))
    else:
        added, kept = unpack(a.src, a.cache_dir)
        print(f'xla_cache: {added} files unpacked into {a.cache_dir}' + (f', {kept} already there' if kept else ''))
    return 0


if __name__ == '__main__':
    sys.exit(main())
