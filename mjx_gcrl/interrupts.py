"""Host-loop helpers of long device programs (training chunks, collection chunks): a wait
that lets Ctrl-C through, and SIGTERM handled as Ctrl-C, so an interrupted run keeps
what it finished."""

from __future__ import annotations

import contextlib
import signal
import threading
import time

import jax


def wait_ready(tree, poll_s: float = 0.01):
    """Block until every array of `tree` is computed, in short sleeps, so Ctrl-C is handled
    within `poll_s` where a blocking wait would hold it until the device is done."""
    leaves = [x for x in jax.tree.leaves(tree) if isinstance(x, jax.Array)]
    while not all(x.is_ready() for x in leaves):
        time.sleep(poll_s)
    return tree


@contextlib.contextmanager
def sigterm_interrupts():
    """SIGTERM raises KeyboardInterrupt inside the block, as Ctrl-C does (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    def handler(signum, frame):
        raise KeyboardInterrupt(f'signal {signum}')
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
