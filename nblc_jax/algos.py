"""The algorithms `--algo` selects, as combinations of one trainer's components.

Every algorithm is the same PPO trainer with some of these switched on:

  barrier     None | "learned" (neural h trained jointly) | "oracle" (the env's analytic
              constraint, as a high-order CBF when its relative degree is 2)
  lyapunov    None | "soft" (CLF decrease with a penalised slack in the filter) |
              "hard" (CLF decrease enforced as a hard constraint, the paper's Eq. 1 as written)
  clip        PPO's clipped surrogate (False: the plain importance-weighted surrogate)
  lagrangian  a Lagrange multiplier on the expected episode cost (PPO-Lagrangian)
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class AlgoSpec:
    barrier: str | None = None
    lyapunov: str | None = None
    clip: bool = True
    lagrangian: bool = False
    doc: str = ""

    @property
    def has_filter(self) -> bool:
        return self.barrier is not None or self.lyapunov is not None

    @property
    def learns_barrier(self) -> bool:
        return self.barrier == "learned"

    @property
    def learns_lyapunov(self) -> bool:
        return self.lyapunov is not None

    @property
    def needs_cost(self) -> bool:
        return self.lagrangian or self.barrier is not None


ALGOS: dict[str, AlgoSpec] = {
    "ppo": AlgoSpec(doc="plain PPO"),
    "ppo_lag": AlgoSpec(lagrangian=True, doc="PPO-Lagrangian on the episode cost"),
    "lyapunov_ppo": AlgoSpec(lyapunov="hard", doc="PPO with a learned Lyapunov filter only"),
    "cbf_ppo": AlgoSpec(barrier="oracle", doc="PPO with the analytic-constraint CBF filter"),
    "nblc": AlgoSpec(barrier="learned", lyapunov="soft", doc="NBLC-PPO, the full method"),
    "nblc_no_barrier": AlgoSpec(lyapunov="soft", doc="NBLC-PPO without the barrier"),
    "nblc_no_lyapunov": AlgoSpec(barrier="learned", doc="NBLC-PPO without the Lyapunov filter"),
    "nblc_no_clip": AlgoSpec(
        barrier="learned", lyapunov="soft", clip=False, doc="NBLC-PPO without PPO's clipping"
    ),
}
