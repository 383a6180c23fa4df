"""Entry points: `run` (train), `bench` (throughput), and their helpers.

Importing this package first imports mujoco.mjx with stdout silenced: it prints a notice when
its optional GPU backend (warp) is absent, which would clutter every command's output.
"""

import contextlib
import io
import warnings

with contextlib.redirect_stdout(io.StringIO()):
    import mujoco.mjx  # noqa: F401

warnings.filterwarnings("ignore", message="Brax System")  # brax's own deprecation notice
