"""bus_env: the world of a self-driving transit bus as Gymnasium environments.

Importing it registers ``BusDecel-v0`` and ``BusTraffic-v0`` (also reachable as
``gym.make("lexbus:BusDecel-v0")`` / ``"lexbus:BusTraffic-v0"`` without a prior import).
"""

from gymnasium.envs.registration import register, registry

from lexbus.bus_env.observation import OBSERVATION_FIELDS, ObservationView
from lexbus.bus_env.params import BusParams

if "BusDecel-v0" not in registry:
    register(id="BusDecel-v0", entry_point="lexbus.bus_env.env:BusDecelEnv")
if "BusTraffic-v0" not in registry:  # highway-env traffic, imported only when made
    register(id="BusTraffic-v0", entry_point="lexbus.bus_env.traffic:BusTrafficEnv")


def __getattr__(name: str) -> object:
    # BusDecelEnv lazily, so `import lexbus.bus_env` stays light for code that only needs params.
    if name == "BusDecelEnv":
        from lexbus.bus_env.env import BusDecelEnv

        return BusDecelEnv
    raise AttributeError(f"module 'lexbus.bus_env' has no attribute {name!r}")


__all__ = ["BusDecelEnv", "BusParams", "OBSERVATION_FIELDS", "ObservationView"]
