"""The keys of the trainer's parameter dict (`TrainState.params`), one network under each.

Every module that reads or writes a network's parameters names it by these constants, never by
its string: a renamed key is then one edit.
"""

POLICY = "policy"
VALUE = "value"
COST_VALUE = "cost_value"  # with the Lagrangian only
BARRIER = "barrier"  # the learned barrier h (model- or experience-labelled)
LYAPUNOV = "lyapunov"  # the learned Lyapunov function V

PPO_KEYS = (POLICY, VALUE, COST_VALUE)  # stepped by PPO's optimiser
CERT_KEYS = (BARRIER, LYAPUNOV)  # stepped by the certificates' optimiser
