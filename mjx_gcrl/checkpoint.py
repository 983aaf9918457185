"""Orbax checkpoints of the whole train state (all seeds), restored into a template.

Orbax writes each step to a temporary directory and renames it when complete, so an
interrupted save never leaves a checkpoint that looks finished. A step may carry a small
JSON dict of host state beside the arrays (`metadata`: a shard rotation's position),
written and renamed with them.
"""

from __future__ import annotations

import os

import jax
import numpy as np
import orbax.checkpoint as ocp


class Checkpoints:
    def __init__(self, directory: str, max_to_keep: int = 2):
        self.directory = os.path.abspath(directory)
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
            item_handlers=ocp.StandardCheckpointHandler())
        self._closed = False

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state, metadata: dict | None = None) -> None:
        self.manager.save(step, args=ocp.args.StandardSave(state), custom_metadata=metadata)
        self.manager.wait_until_finished()

    def metadata(self, step: int) -> dict:
        """The `metadata` saved with `step` ({} if none)."""
        return dict(self.manager.metadata(step).custom_metadata or {})

    def restore(self, template, step: int | None = None):
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f'no checkpoint in {self.directory}')
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        restored = self.manager.restore(step, args=ocp.args.StandardRestore(abstract))
        # Restored leaves keep the template's structure; make sure nothing silently changed shape.
        for a, b in zip(jax.tree.leaves(template), jax.tree.leaves(restored)):
            if np.shape(a) != np.shape(b):
                raise ValueError(f'checkpoint in {self.directory} does not match this config '
                                 f'(leaf shape {np.shape(b)} vs {np.shape(a)})')
        return restored, step

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self):
        """Stop the manager's background threads; a second call does nothing."""
        if not self._closed:
            self.manager.close()
            self._closed = True
