"""bus_env: the world of a self-driving transit bus as Gymnasium environments."""

from bus_env.params import BusParams

__all__ = ["BusParams"]
