"""SeqWM-JAX: Sequential World Models for multi-robot cooperation (ICLR 2026) in JAX/Flax.

Public entry points: :func:`make_agent` and :func:`update` (agent-wise world models and the
sequential update), :func:`plan` (the sequential MPPI planner), and ``seqwm_jax.train.train``
(the whole job; imported lazily because it pulls in the environments).
"""

from seqwm_jax.agent import AgentState, make_agent, update
from seqwm_jax.planner import PlannerState, init_planner_state, plan
from seqwm_jax.types import Batch

__version__ = "0.1.0"

__all__ = ["AgentState", "Batch", "PlannerState", "init_planner_state", "make_agent", "plan",
           "update"]
