"""The benchmark's controllers by name (docs/design.md, "Benchmark output").

Each :class:`ControllerSpec` builds, for a fresh env of a suite, the env the episode runs in
(possibly wrapped in :class:`lexbus.controllers.MPCShield`) and the policy that drives it (anything
with stable-baselines3's ``predict``). A controller whose parts are missing (a pretrained agent
not shipped, an optional module absent) raises :class:`ControllerUnavailable` with the reason;
the benchmark skips it and says so.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any


class ControllerUnavailable(RuntimeError):
    """A controller that cannot be built here (missing pretrained file, module, ...)."""


@dataclass(frozen=True)
class ControllerSpec:
    """A named controller of the benchmark.

    Attributes:
        name: the row name.
        description: one line.
        build: env -> (env to run, policy with ``predict``).
        quick: part of ``lexbus bench --quick``.
        env_config: env config entries this row overrides in every suite (e.g. the paper's
            actuator for the compensation rows).
    """

    name: str
    description: str
    build: Callable[[Any], tuple[Any, Any]]
    quick: bool = True
    env_config: Mapping[str, Any] = field(default_factory=dict)


def _lexmpc(policy: str, speed_levels: str = "boundary") -> Callable[[Any], tuple[Any, Any]]:
    def build(env: Any) -> tuple[Any, Any]:
        from lexbus.controllers.mpc import LexMPC

        return env, LexMPC(policy, env=env, speed_levels=speed_levels)

    return build


def _lexmpc_passenger(env: Any) -> tuple[Any, Any]:
    from lexbus.controllers.mpc import PASSENGER_LEVELS, LexMPC

    return env, LexMPC("strict", env=env, speed_levels="settling", **PASSENGER_LEVELS)


def _weighted(env: Any) -> tuple[Any, Any]:
    from lexbus.controllers.weighted import WeightedMPC

    return env, WeightedMPC(env=env)


def _defensive(env: Any) -> tuple[Any, Any]:
    from lexbus.controllers.defensive import DefensiveMPC

    return env, DefensiveMPC(env=env)


def _idm(env: Any) -> tuple[Any, Any]:
    from lexbus.controllers.baselines import IDMPolicy

    return env, IDMPolicy(env)


def _ttc(env: Any) -> tuple[Any, Any]:
    from lexbus.controllers.baselines import TTCBrakePolicy

    return env, TTCBrakePolicy(env)


def _random_shield(env: Any) -> tuple[Any, Any]:
    from lexbus.controllers.baselines import RandomPolicy
    from lexbus.controllers.shield import MPCShield

    return MPCShield(env), RandomPolicy()


def _strict_with(compensation: str | None) -> Callable[[Any], tuple[Any, Any]]:
    def build(env: Any) -> tuple[Any, Any]:
        from lexbus.controllers.mpc import LexMPC

        return env, LexMPC("strict", env=env, compensation=compensation)

    return build


#: The real bus of Sec. VI: 0.2 s delay, 0.42 m/s^2 extra deceleration.
PAPER_ACTUATOR = {"actuator": "paper"}


def _pretrained(name: str) -> Callable[[Any], tuple[Any, Any]]:
    """A shipped agent (``training.load_pretrained``) in the shield it was trained with."""
    def build(env: Any) -> tuple[Any, Any]:
        try:
            from lexbus.training import load_pretrained
        except ImportError as err:
            raise ControllerUnavailable(f"training.load_pretrained is missing: {err}") from err
        try:
            agent = load_pretrained(name)
        except (FileNotFoundError, KeyError, ValueError) as err:
            raise ControllerUnavailable(f"pretrained agent {name!r}: {err}") from err
        try:
            return agent.wrap(env), agent
        except ValueError as err:  # the env's observation lacks a field the agent reads
            raise ControllerUnavailable(f"pretrained agent {name!r} on this env: {err}") from err

    return build


CONTROLLERS: dict[str, ControllerSpec] = {spec.name: spec for spec in (
    ControllerSpec("lexmpc-strict", "LexMPC, strict passenger-safety limit, LexP (10)",
                   _lexmpc("strict")),
    ControllerSpec("lexmpc-strict-settling",
                   "LexMPC (10) with settling speed levels (no acceleration ringing)",
                   _lexmpc("strict", "settling")),
    ControllerSpec("lexmpc-passenger",
                   "LexMPC (10), settling, with passenger levels: braking beyond 1.8 m/s^2 and "
                   "jerk beyond 1 m/s^3 (ours)",
                   _lexmpc_passenger),
    ControllerSpec("lexmpc-at-all-cost", "LexMPC, avoid collisions at all cost, LexP (8)",
                   _lexmpc("at_all_cost")),
    ControllerSpec("lexmpc-by-kind", "LexMPC, (8) for people, (10) for objects (Sec. IV)",
                   _lexmpc("by_kind")),
    ControllerSpec("weighted-mpc", "weighted QP (11) approximating (10)", _weighted),
    ControllerSpec("defensive-mpc", "defensive LexMPC around pedestrians (Sec. VII)",
                   _defensive),
    ControllerSpec("idm", "highway-env's Intelligent Driver Model with bus parameters", _idm),
    ControllerSpec("ttc-brake", "cruise control + stop-line braking + TTC emergency brake",
                   _ttc),
    ControllerSpec("random+shield", "uniform random jerk inside the MPC shield",
                   _random_shield),
    ControllerSpec("sac", "SAC (pretrained), no shield", _pretrained("sac")),
    ControllerSpec("sac+shield", "SAC (pretrained, trained with the shield) in the shield",
                   _pretrained("sac-shield")),
    ControllerSpec("ppo+shield", "PPO (pretrained, trained with the shield) in the shield",
                   _pretrained("ppo-shield")),
    ControllerSpec("imitation", "torch MLP imitating LexMPC strict (pretrained)",
                   _pretrained("imitation")),
    ControllerSpec("imitation+shield", "the imitation policy in the shield",
                   _pretrained("imitation-shield")),
    ControllerSpec("agent", "the best shipped learned controller: LexMPC (10) settling plus a "
                   "learned residual jerk (training/residual.py), in the shield",
                   _pretrained("agent")),
    ControllerSpec("agent-no-correction", "the agent with its learned correction switched off "
                   "(= lexmpc-strict-settling in the shield)",
                   _pretrained("agent-no-correction"), quick=False),
    ControllerSpec("lexmpc-uncompensated",
                   "LexMPC strict on the paper's actuator (0.2 s, 0.42 m/s^2), no compensation",
                   _strict_with(None), quick=False, env_config=PAPER_ACTUATOR),
    ControllerSpec("lexmpc-compensated",
                   "LexMPC strict on the paper's actuator with delay/offset pre-compensation",
                   _strict_with("auto"), env_config=PAPER_ACTUATOR),
)}


def controller_names() -> list[str]:
    """Every controller name, in table order."""
    return list(CONTROLLERS)


def get_controller(name: str) -> ControllerSpec:
    """The spec of ``name`` (``ValueError`` listing the valid names otherwise)."""
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}"
                         ) from None


def availability(name: str, env: Any) -> str | None:
    """None if ``name`` can be built on ``env``, else the reason it cannot."""
    try:
        get_controller(name).build(env)
    except ControllerUnavailable as err:
        return str(err)
    return None
