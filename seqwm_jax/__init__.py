"""SeqWM-JAX: Sequential World Models for multi-robot cooperation (ICLR 2026) in JAX/Flax."""

__version__ = "0.1.0"

from seqwm_jax.planner import PlannerState, init_planner_state, plan  # noqa: E402,F401
from seqwm_jax.agent import AgentState, make_agent, update  # noqa: E402,F401
from seqwm_jax.types import Batch  # noqa: E402,F401
