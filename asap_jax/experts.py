"""The rule-based expert driver, re-exported from the simulator side.

The code lives in ``envs.highway.expert`` (sim agents sit beside the environment); this module
keeps ``from asap_jax.experts import RuleExpertConfig, expert_action`` working.
"""

from envs.highway.expert import RuleExpertConfig, expert_action

__all__ = ["RuleExpertConfig", "expert_action"]
