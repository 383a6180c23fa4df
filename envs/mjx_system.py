"""A MuJoCo model stepped through MJX, seen as a state-space system s = (qpos, qvel).

For a model with nq = nv (slide and hinge joints only) and nu actuators:

    s = (qpos, qvel),  shape (2 nv,);   a = ctrl,  shape (nu,)
    f(s, a)    = (qvel, qacc),   qacc from `mjx.forward` on Data(qpos, qvel, ctrl = a)
    step(s, a) = `n_substeps` calls of `mjx.step` from Data(qpos, qvel, ctrl = a)

so f is MuJoCo's own continuous-time dynamics (passive, actuator and bias forces through the
mass matrix; nothing hand-written) and step its own integrator. Both are differentiable JAX.
Every Data is rebuilt from s: the models here hold no state beyond (qpos, qvel) (no actuator
activations, no contacts or other constraints, hence no solver warm start), so nothing is lost,
and an env's step and its `integrate(s, a)` are one function.

LAPACK: MJX factorises a dense mass matrix with `jax.scipy.linalg.cho_factor`, which lowers to
`lapack_spotrf_ffi` / `lapack_strsm_ffi` custom calls; batched under vmap these deadlock the
XLA CPU thread pool of jaxlib 0.10.x when as many run at once as it has threads (2 cores:
two). `nblc_jax.cpu_linalg` now lowers them without LAPACK in the trainer's programs, which is
what lets an outside env with a dense mass matrix train; the models here were written before
that and keep `<option jacobian="sparse"/>` (MJX's own sparse LDL factorisation, plain JAX
ops; checked here), so their recorded results hold as they are. With no
constraints the solver adds nothing (its Newton step would call cho_factor too). Of the
integrators, Euler and RK4 stay LAPACK-free; implicit/implicitfast call cho_factor on the full
mass matrix whatever the jacobian option.

Compile time: each copy of mjx.forward in a program costs one to three seconds of XLA CPU
compile, and the trainer holds dozens (rollout, evaluation, labels, filter, barrier loss and
their derivatives). So the models use Euler (one forward per substep; RK4 holds two copies),
with its implicit damping off (`eulerdamp="disable"`: one factorisation less per substep; the
damping is then explicit, stable at these timesteps), the substeps run in a loop, and `dynamics`
and `step` are jitted so that each call site reuses one trace.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx


class MjxSystem:
    """The model in `xml` as (f, step) on state vectors; see the module docstring.

    Args:
      xml: an MJCF model with slide/hinge joints only, `jacobian="sparse"` and no constraints.
      n_substeps: `mjx.step` calls per env step; the env's dt is n_substeps * opt.timestep.
    """

    def __init__(self, xml: str, n_substeps: int = 1):
        mj_model = mujoco.MjModel.from_xml_string(xml)
        if mj_model.opt.jacobian != mujoco.mjtJacobian.mjJAC_SPARSE:
            raise ValueError('MJX models here need <option jacobian="sparse"/> (see module docstring)')
        if mj_model.nq != mj_model.nv:
            raise ValueError("MjxSystem supports slide and hinge joints only (nq == nv)")
        self.mj_model = mj_model
        self.model = mjx.put_model(mj_model)
        self.nv, self.nu = mj_model.nv, mj_model.nu
        self.n_substeps = n_substeps
        self.dt = n_substeps * float(mj_model.opt.timestep)
        self._data = mjx.make_data(self.model)
        # MJX sizes its constraint rows statically (every possible contact, limit, ...).
        if self._data._impl.efc_J.shape[0]:
            raise ValueError("MjxSystem models must have no constraints (contacts, limits)")
        self.dynamics = jax.jit(self._dynamics)
        self.step = jax.jit(self._step)

    def data(self, s: jax.Array, a: jax.Array) -> mjx.Data:
        """An mjx.Data at state s (2 nv,) with ctrl = a (nu,)."""
        return self._data.replace(qpos=s[: self.nv], qvel=s[self.nv :], ctrl=a)

    def _dynamics(self, s: jax.Array, a: jax.Array) -> jax.Array:
        """ds/dt = (qvel, qacc) at s with ctrl a, qacc from mjx.forward."""
        d = mjx.forward(self.model, self.data(s, a))
        return jnp.concatenate([d.qvel, d.qacc])

    def _step(self, s: jax.Array, a: jax.Array) -> jax.Array:
        """The state after n_substeps mjx.step calls from s with ctrl a held."""
        # A loop rather than unrolled: compile time grows with every copy of MJX's step.
        substep = lambda _, d: mjx.step(self.model, d)  # noqa: E731
        d = jax.lax.fori_loop(0, self.n_substeps, substep, self.data(s, a))
        return jnp.concatenate([d.qpos, d.qvel])


class MjxTask:
    """The protocol members an env gets from its `self.system` (an MjxSystem): `dt`,
    `state_size` = 2 nv, `dynamics` (MuJoCo's f) and `integrate` (MuJoCo's step)."""

    system: MjxSystem

    @property
    def dt(self) -> float:
        return self.system.dt

    @property
    def state_size(self) -> int:
        return 2 * self.system.nv

    def dynamics(self, s: jax.Array, a: jax.Array) -> jax.Array:
        """ds/dt = (qvel, qacc) from mjx.forward, for s (2 nv,) and a (nu,) in [-1, 1]^nu."""
        return self.system.dynamics(s, a)

    def integrate(self, s: jax.Array, a: jax.Array) -> jax.Array:
        """The env's own step on s: n_substeps MJX steps, dt in all."""
        return self.system.step(s, a)
