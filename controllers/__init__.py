"""controllers: the paper's lexicographic MPC, its weighted QP, the shield, defensive driving.

Every controller is a policy with stable-baselines3's ``predict`` signature.
"""

from controllers.defensive import DefensiveConfig, DefensiveMPC, step_in_region
from controllers.lexqp import Level, LexQP, LexSettings, LexSolution
from controllers.mpc import LeadVehicle, LexMPC
from controllers.plan import Plan
from controllers.shield import MPCShield, ShieldConfig
from controllers.weighted import WeightedMPC, WeightedSettings

__all__ = [
    "DefensiveConfig",
    "DefensiveMPC",
    "LeadVehicle",
    "Level",
    "LexMPC",
    "LexQP",
    "LexSettings",
    "LexSolution",
    "MPCShield",
    "Plan",
    "ShieldConfig",
    "WeightedMPC",
    "WeightedSettings",
    "step_in_region",
]
