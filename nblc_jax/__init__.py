"""NBLC-JAX: PPO with a learned neural barrier and Lyapunov safety filter, in JAX on Brax.

mujoco.mjx prints a notice on stdout when its optional GPU backend (warp) is absent; brax
imports it, and so does every module here that uses Brax's env API. It is imported first, here,
silenced, so that no command or notebook shows it.
"""

import contextlib
import io
import warnings

with contextlib.redirect_stdout(io.StringIO()):
    import mujoco.mjx  # noqa: F401

warnings.filterwarnings("ignore", message="Brax System")  # brax's own deprecation notice
