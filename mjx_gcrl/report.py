"""The ledger's table and learning curves from run directories and summary files.

  python -m mjx_gcrl.report results/ [runs/<run> ... path/to/summary.json] [--out DIR]

Writes DIR/results.md (per dataset: agent, protocol, seeds, updates, success mean +- std
over seeds at the last evaluation, per task, and the published figures beside them) and
DIR/curves.png (success against updates, mean and mean +- std over seeds, one panel per
dataset, agents overlaid; needs matplotlib, `pip install -e ".[plots]"`).

A path is a summary file, a run directory (its summary.json), or a directory searched for
both (e.g. results/). Summaries of the same dataset, agent, protocol and settings with
disjoint seeds (one protocol row run as two calls, seeds 0-3 and 4-7) become one row.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import sys
from typing import Annotated

import numpy as np
import tyro

from mjx_gcrl import ledger
from mjx_gcrl.datafiles import atomic_file
from mjx_gcrl.ledger import LedgerError
from mjx_gcrl.published import published_for


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    """Tabulate and plot ledger summaries."""

    paths: Annotated[tuple[str, ...], tyro.conf.Positional]
    """Run directories, summary files, or directories holding them (e.g. results/)."""
    out: str = 'report'
    """Directory for results.md and curves.png."""


@dataclasses.dataclass
class Row:
    """Summaries of one (dataset, agent, protocol, settings), their seeds side by side."""

    dataset: str
    agent: str
    protocol: str
    dtype: str
    seeds: list
    updates: np.ndarray
    """[E] update count of each evaluation."""
    success: np.ndarray
    """[E, seeds, tasks]."""
    sources: list
    summaries: list

    @property
    def final(self) -> np.ndarray:
        """[seeds] success over the tasks at the last evaluation."""
        return self.success[-1].mean(-1)


def find_summaries(path: str, note=lambda msg: print(msg, file=sys.stderr)) -> list[str]:
    """The summary files a path stands for; LedgerError naming the path if it stands for none."""
    if os.path.isfile(path):
        return [path]
    if not os.path.isdir(path):
        raise LedgerError(f'{path}: no such file or directory')
    own = os.path.join(path, ledger.SUMMARY_FILE)
    if os.path.isfile(own):
        return [own]
    if os.path.isfile(os.path.join(path, 'config.json')):
        raise LedgerError(f'{path}: a run directory without {ledger.SUMMARY_FILE}: the run has not finished, '
                          'or it was written before the ledger')
    found = []
    for root, dirs, files in os.walk(path):
        dirs.sort()
        if root != path and 'config.json' in files:  # a run directory: its summary only, not its checkpoints
            dirs[:] = []
            if ledger.SUMMARY_FILE in files:
                found.append(os.path.join(root, ledger.SUMMARY_FILE))
            else:
                note(f'note: {root} skipped: a run without {ledger.SUMMARY_FILE} (not finished)')
            continue
        for name in sorted(files):
            if not name.endswith('.json'):
                continue
            file = os.path.join(root, name)
            try:
                with open(file) as f:
                    d = json.load(f)
            except json.JSONDecodeError as e:
                raise LedgerError(f'{file}: not JSON ({e}); every .json file under {path} must parse') from None
            if ledger.is_summary(d):
                found.append(file)
    if not found:
        raise LedgerError(f'{path}: neither a run directory (no {ledger.SUMMARY_FILE}) nor a summary file, and no '
                          'ledger summary below it')
    return found


def load(paths) -> list[tuple[str, dict]]:
    out = []
    for p in paths:
        out += [(f, ledger.load_summary(f)) for f in find_summaries(p)]
    return out


def _settings_key(s: dict) -> tuple:
    return (s['dataset'], s['agent'], s['protocol'], s['dtype'], s['eval_episodes'],
            json.dumps(s['config_changes'], sort_keys=True), tuple(e['updates'] for e in s['evaluations']))


def merge(loaded: list[tuple[str, dict]]) -> list[Row]:
    """One Row per (dataset, agent, protocol, settings, evaluation updates): the seeds of its
    summaries side by side. The same seed twice is refused, naming both files."""
    groups: dict = {}
    for src, s in loaded:
        groups.setdefault(_settings_key(s), []).append((src, s))
    rows = []
    for key, members in groups.items():
        seen: dict = {}
        for src, s in members:
            for seed in s['seeds']:
                if seed in seen:
                    raise LedgerError(f'seed {seed} of {s["dataset"]} {s["agent"]} ({s["protocol"]}) is in both '
                                      f'{seen[seed]} and {src}; keep one of them')
                seen[seed] = src
        members.sort(key=lambda m: min(m[1]['seeds']))
        tables = [ledger.success_table(s) for _, s in members]
        s0 = members[0][1]
        rows.append(Row(dataset=s0['dataset'], agent=s0['agent'], protocol=s0['protocol'], dtype=s0['dtype'],
                        seeds=[seed for _, s in members for seed in s['seeds']], updates=tables[0][0],
                        success=np.concatenate([t[1] for t in tables], axis=1),
                        sources=[src for src, _ in members], summaries=[s for _, s in members]))
    rows.sort(key=lambda r: (r.dataset, r.protocol, r.agent, r.updates[-1]))
    return rows


def _pct(x) -> str:
    return f'{100 * x:.1f}'


def _short_updates(n: int) -> str:
    return f'{n // 1_000_000}M' if n % 1_000_000 == 0 else f'{n // 1000}k' if n % 1000 == 0 else str(n)


def _seed_ids(seeds) -> str:
    s = sorted(seeds)
    return f'{s[0]}-{s[-1]}' if s == list(range(s[0], s[-1] + 1)) and len(s) > 1 else ','.join(map(str, s))


def _wall(summary: dict) -> str:
    """A summary's wall-clock, total / compile, and where a resumed run's last process began
    (train.py --resume, or a ledger job taken up again by a later call): its seconds are
    that process's alone."""
    w = summary['wall_clock_s']
    compile_s = w.get('compile')
    text = f"{w.get('total')} / {'-' if compile_s is None else compile_s}"
    m = re.search(r'resumed at update (\d+)', summary.get('source') or '')
    return text + (f' (from update {int(m.group(1)):,})' if m else '')


def table_md(rows: list[Row]) -> str:
    """results.md: one table per dataset (ours), the published figures in their own column."""
    lines = ['# Results ledger', '',
             'Success % at the last evaluation: mean +- std over seeds (population std) of each seed\'s success '
             'over the tasks; per task: the mean over seeds. "Published" is other papers\' figure at its update '
             'count, for comparison only: it is not part of our mean or curves.', '']
    for dataset in sorted({r.dataset for r in rows}):
        lines += [f'## {dataset}', '',
                  '| agent | protocol | dtype | seeds | updates | success % | per task % | published % (not ours) |',
                  '|---|---|---|---|---|---|---|---|']
        for r in (r for r in rows if r.dataset == dataset):
            pub = '; '.join(f'{p.success:g} at {_short_updates(p.updates)} ({p.source})'
                            for p in published_for(r.dataset, r.agent)) or '-'
            lines.append(f'| {r.agent} | {r.protocol} | {r.dtype} | {len(r.seeds)} ({_seed_ids(r.seeds)}) | '
                         f'{int(r.updates[-1]):,} | {_pct(r.final.mean())} +- {_pct(r.final.std())} | '
                         + ' '.join(f'{100 * x:.0f}' for x in r.success[-1].mean(0)) + f' | {pub} |')
        lines.append('')
    lines += ['## Provenance', '',
              "One line per summary. A resumed run's wall-clock is that of its last process, from the update it "
              'resumed at.', '',
              '| dataset | agent | protocol | dtype | seeds | device | wall-clock s (total / compile) | commit '
              '| summary |',
              '|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        for s, src in zip(r.summaries, r.sources):
            commit = (s.get('commit') or 'unknown')[:10] + ('+dirty' if s.get('dirty') else '')
            lines.append(f"| {r.dataset} | {r.agent} | {r.protocol} | {r.dtype} | {_seed_ids(s['seeds'])} | "
                         f"{s['device']['kind']} x{s['device']['count']} | {_wall(s)} | {commit} | `{src}` |")
    return '\n'.join(lines) + '\n'


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise LedgerError('curves.png needs matplotlib: pip install -e ".[plots]"') from None
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _dtype_part(dtype: str) -> str:
    """A curve's label names its dtype where it is not float32 (the ledger's default)."""
    return '' if dtype == 'float32' else f'{dtype}, '


def curves_figure(rows: list[Row]):
    """(figure, {dataset: axes}): one panel per dataset; each row's mean over seeds against
    updates, with a band of mean +- std over seeds (clipped to 0-100)."""
    plt = _pyplot()
    datasets = sorted({r.dataset for r in rows})
    cols = min(3, len(datasets))
    nrows = -(-len(datasets) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.2 * nrows), squeeze=False)
    panels = dict(zip(datasets, axes.flat))
    # one colour per agent in every panel; a dtype other than float32 dashed
    palette = plt.rcParams['axes.prop_cycle'].by_key()['color']
    colour = {agent: palette[i % len(palette)] for i, agent in enumerate(sorted({r.agent for r in rows}))}
    for dataset, ax in panels.items():
        for r in (r for r in rows if r.dataset == dataset):
            per_seed = 100 * r.success.mean(-1)  # [E, seeds]
            mean, std = per_seed.mean(1), per_seed.std(1)
            ax.plot(r.updates, mean, marker='o', markersize=3, color=colour[r.agent],
                    linestyle='-' if r.dtype == 'float32' else '--',
                    label=f'{r.agent} ({r.protocol}, {_dtype_part(r.dtype)}{len(r.seeds)} seeds)')
            lo, hi = np.clip(mean - std, 0, 100), np.clip(mean + std, 0, 100)
            if len(r.updates) == 1:  # one evaluation (a time-budgeted run): its band as a bar, a band has no width
                ax.vlines(r.updates, lo, hi, color=colour[r.agent], alpha=0.4, linewidth=6)
            else:
                ax.fill_between(r.updates, lo, hi, color=colour[r.agent],
                                alpha=0.2 if r.dtype == 'float32' else 0.1, linewidth=0)
        ax.set_title(dataset, fontsize=10)
        ax.set_xlabel('updates')
        ax.set_ylabel('success % (ours)')
        ax.set_ylim(-2, 102)
        ax.set_xlim(left=0)  # from no updates: a single evaluation is not a panel of its own scale
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(datasets):]:
        ax.axis('off')
    fig.tight_layout()
    return fig, panels


def plot_curves(rows: list[Row], path: str) -> str:
    """curves.png (curves_figure), written atomically."""
    plt = _pyplot()
    fig, _ = curves_figure(rows)
    with atomic_file(path) as f:
        fig.savefig(f, dpi=90, format='png')
    plt.close(fig)
    return path


def report(paths, out: str) -> tuple[str, str]:
    """Write out/results.md, then out/curves.png; returns their paths."""
    from mjx_gcrl.runner import atomic_write
    if not paths:
        raise LedgerError('no paths given: name run directories, summary files or directories holding them '
                          '(e.g. results/)')
    rows = merge(load(paths))
    os.makedirs(out, exist_ok=True)
    md = os.path.join(out, 'results.md')
    atomic_write(md, table_md(rows))
    return md, plot_curves(rows, os.path.join(out, 'curves.png'))


def main(argv=None):
    cfg = tyro.cli(ReportConfig, args=argv)
    try:
        md, png = report(cfg.paths, cfg.out)
    except LedgerError as e:
        sys.exit(f'error: {e}')
    print(f'wrote {md} and {png}')


if __name__ == '__main__':
    main()
