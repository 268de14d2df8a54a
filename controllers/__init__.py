"""controllers: the paper's lexicographic MPC, its weighted QP, the shield, defensive driving.

Every controller is a policy with stable-baselines3's ``predict`` signature.
"""

from lexbus.controllers.defensive import DefensiveConfig, DefensiveMPC, step_in_region
from lexbus.controllers.lexqp import Level, LexQP, LexSettings, LexSolution
from lexbus.controllers.mpc import LeadVehicle, LexMPC
from lexbus.controllers.plan import Plan
from lexbus.controllers.shield import MPCShield, ShieldConfig
from lexbus.controllers.weighted import WeightedMPC, WeightedSettings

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
