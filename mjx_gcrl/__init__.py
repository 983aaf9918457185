"""mjx_gcrl: offline goal-conditioned RL on MuJoCo MJX mazes."""


def _import_mjx_quietly():
    """MJX prints 'Failed to import warp' (twice) at import when its optional Warp backend is
    not installed, which this project does not use; anything else it prints is passed on."""
    import contextlib
    import io
    import sys

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx  # noqa: F401
    rest = [line for line in buf.getvalue().splitlines(keepends=True)
            if not line.startswith(('Failed to import warp', 'Failed to import mujoco_warp'))]
    sys.stdout.write(''.join(rest))


_import_mjx_quietly()
