"""The compiled polish and certificate (:mod:`lexbus.controllers.certificate_kernels`, called by
:func:`lexbus.controllers.certificate.polish` / :func:`~lexbus.controllers.certificate.certify`)
against their NumPy implementation (tests/certificate_reference.py), and their soundness: a
certified point is the exact path's plan."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from certificate_reference import certify as certify_ref
from certificate_reference import polish as polish_ref
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_certificate import _states

import lexbus.controllers.lexqp as lexqp
from lexbus.controllers.certificate import certify, polish
from lexbus.controllers.lexqp import LexSettings
from lexbus.controllers.mpc import LexMPC
from lexbus.evaluation.check_daqp import lex_worse

#: the formulations: name -> (policy, LexMPC keyword arguments)
VARIANTS: dict[str, tuple[str, dict]] = {
    "comfort": ("comfort", {}),
    "at_all_cost": ("at_all_cost", {}),
    "strict": ("strict", {}),
    "passenger": ("strict", {"speed_levels": "settling", "passenger_accel": 1.8,
                             "comfort_jerk": 1.0}),
}

State = tuple[float, float, "float | None", "float | None"]


def _close_states(n: int, seed: int) -> list[State]:
    """States with an obstacle 0-3 m ahead: mostly infeasible (the relaxed hierarchy)."""
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(0, 11.11)), float(rng.uniform(-3, 1)), float(rng.uniform(0, 3)),
             [None, 0.35, 0.8][int(rng.integers(3))]) for _ in range(n)]


def _capture(mpc: LexMPC, states: list[State], monkeypatch: pytest.MonkeyPatch) -> list[tuple]:
    """The arguments of every polish call of ``mpc`` on the DAQP backend (DAQP's candidate, the
    stacked bounds, ``relaxed``, the settings and the bounds' scale), one per state where DAQP
    returned a point."""
    calls: list[tuple] = []
    original: Callable = lexqp.polish

    def spy(*args):
        calls.append(args)
        return original(*args)

    monkeypatch.setattr(lexqp, "polish", spy)
    for v0, a0, obs, first in states:
        mpc.plan(v0, a0, 11.11, obs, first_interval=first)
    monkeypatch.setattr(lexqp, "polish", original)
    return calls


def _same_point(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return bool(np.max(np.abs(a - b)) <= 1e-9 * (1.0 + np.max(np.abs(a))))


def _same_verdict(a, b, blocks, relaxed: bool, scale: np.ndarray) -> bool:
    """Same ok and failed block, the same values and violations up to round-off (a row's
    violation to 1e-11 of its bound scale plus itself: A z is summed in another order; a value,
    a sum of squares, to the matching first-order error)."""
    if a.ok != b.ok or a.failed != b.failed:
        return False
    spans = blocks.tables.spans[1 if relaxed and blocks.mC else 0]
    for (start, stop), x, y, vx, vy in zip(spans, a.violations, b.violations, a.values,
                                         b.values, strict=True):
        d = 1e-11 * (scale[start:stop] + np.abs(x))
        if np.any(np.abs(x - y) > d):
            return False
        dmax = float(np.max(d, initial=0.0))
        dv = 2.0 * np.sqrt(abs(vx)) * dmax + (stop - start) * dmax**2 + 1e-9 * abs(vx)
        if abs(vx - vy) > dv:
            return False
    return bool(np.all(np.abs(a.hard_violation - b.hard_violation)
                       <= 1e-11 * scale[blocks.p:blocks.p + blocks.mC]))


def _borderline(blocks, z, lower, upper, relaxed, cs, scale) -> bool:
    """The reference's verdict flips between kkt_tol / 2 and 2 kkt_tol: a stationarity
    residual within a factor 2 of its limit, which round-off in the gradient decides."""
    verdicts = {certify_ref(blocks, z, lower, upper, relaxed,
                            replace(cs, kkt_tol=cs.kkt_tol * f), scale).ok for f in (0.5, 2.0)}
    return len(verdicts) == 2


def _agreement(calls: list[tuple], perturb: float, seed: int) -> dict[str, int]:
    """Polish and certify by both implementations on every call (the candidate perturbed by
    ``perturb`` m/s^2 when > 0: mostly wrong candidates); each certify on the reference's
    polished point. Returns the counts: cases, exact agreements, the disagreements by kind,
    certified.

    Two kinds of disagreement are round-off, not a different rule, and counted apart: polished
    points that differ (beyond 1e-9) where both implementations reject both points with the
    same verdict (a wrong face: its least squares are ill-conditioned, so two factorisations
    differ by cond x eps), and verdicts that differ where the reference's own verdict flips
    within a factor 2 of kkt_tol (:func:`_borderline`). Any other disagreement is a bug."""
    rng = np.random.default_rng(seed)
    out = {"cases": 0, "agree": 0, "certified": 0, "polish_rejected_both": 0,
           "verdict_borderline": 0, "polish_differs": 0, "verdict_differs": 0}
    for blocks, z, lower, upper, relaxed, cs, scale in calls:
        if perturb > 0:
            z = z + perturb * rng.standard_normal(z.size)
        zr = polish_ref(blocks, z, lower, upper, relaxed, cs, scale)
        zk = polish(blocks, z, lower, upper, relaxed, cs, scale)
        out["cases"] += 1
        args = (lower, upper, relaxed, cs, scale)
        if not _same_point(zr, zk):
            both = zr is not None and zk is not None
            cr = certify_ref(blocks, zr, *args) if both else None
            ck = certify(blocks, zk, *args) if both else None
            rejected = both and not cr.ok and not ck.ok and cr.failed == ck.failed
            out["polish_rejected_both" if rejected else "polish_differs"] += 1
            continue
        if zr is None:
            out["agree"] += 1
            continue
        cr = certify_ref(blocks, zr, *args)
        ck = certify(blocks, zr, *args)
        out["certified"] += ck.ok
        if _same_verdict(cr, ck, blocks, relaxed, scale):
            out["agree"] += 1
        elif cr.ok != ck.ok and _borderline(blocks, zr, *args):
            out["verdict_borderline"] += 1
        else:
            out["verdict_differs"] += 1
    return out


@pytest.mark.parametrize("name", list(VARIANTS))
def test_compiled_polish_and_certify_agree_with_the_reference(
        name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """On ~2,000 random states (obstacles 0-90 m, none, and 0-3 m: the relaxed hierarchy) the
    compiled polish returns the reference's point (1e-9 relative) or both None, and the compiled
    certify the same verdict, failed block and values; likewise from perturbed candidates
    (every fourth state, 1e-3 m/s^2). The round-off disagreements of :func:`_agreement` are at
    most 1 in 100 cases."""
    policy, kwargs = VARIANTS[name]
    mpc = LexMPC(policy, settings=LexSettings(backend="daqp"), **kwargs)
    calls = _capture(mpc, _states(1700, 21) + _close_states(300, 22), monkeypatch)
    assert len(calls) >= 1900
    good = _agreement(calls, 0.0, 0)
    wrong = _agreement(calls[::4], 1e-3, 1)
    print(f"{name}: DAQP candidates {good}; perturbed candidates {wrong}")
    for counts in (good, wrong):
        assert counts["polish_differs"] == 0 and counts["verdict_differs"] == 0
        assert counts["agree"] >= counts["cases"] - max(1, counts["cases"] // 100)
    assert good["certified"] >= 0.8 * good["cases"]
    assert wrong["certified"] < wrong["cases"] // 10  # the wrong candidates are caught


_MPC: dict[str, tuple[LexMPC, LexMPC]] = {}


def _pair(name: str) -> tuple[LexMPC, LexMPC]:
    """(DAQP-backend, exact) controllers of a variant, built once."""
    if name not in _MPC:
        policy, kwargs = VARIANTS[name]
        _MPC[name] = (LexMPC(policy, settings=LexSettings(backend="daqp"), **kwargs),
                      LexMPC(policy, settings=LexSettings(backend="active_set"), **kwargs))
    return _MPC[name]


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(list(VARIANTS)), v0=st.floats(0.0, 11.11), a0=st.floats(-3.0, 1.0),
       obstacle=st.one_of(st.none(), st.floats(0.0, 90.0)),
       first=st.sampled_from([None, 0.35, 0.8]), perturb=st.sampled_from([0.0, 1e-4, 1e-2]),
       seed=st.integers(0, 2**16))
def test_a_compiled_certificate_is_the_exact_plan(
        name: str, v0: float, a0: float, obstacle: float | None, first: float | None,
        perturb: float, seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Soundness: whenever the compiled certificate certifies DAQP's candidate (or a perturbed
    one, after the polish), the point is the exact backend's plan (1e-6 m/s^2), or the exact
    plan used its hard-row band and is lexicographically no better."""
    daqp_mpc, exact_mpc = _pair(name)
    calls = _capture(daqp_mpc, [(v0, a0, obstacle, first)], monkeypatch)
    if not calls:
        return
    blocks, z, lower, upper, relaxed, cs, scale = calls[0]
    z = z + perturb * np.random.default_rng(seed).standard_normal(z.size)
    zp = polish(blocks, z, lower, upper, relaxed, cs, scale)
    if zp is None or not certify(blocks, zp, lower, upper, relaxed, cs, scale).ok:
        return
    ref = exact_mpc.plan(v0, a0, 11.11, obstacle, first_interval=first)
    if np.max(np.abs(zp - ref.accel[1:-1])) <= 1e-6:
        return
    # The one exception: the exact path accepts hard rows violated within its band (1e-9),
    # which can buy its first level ~1e-7 at a cost of ~1e-6 m/s^2 (at rest 1 m before an
    # obstacle); then the certified point must be lexicographically as good as its plan.
    v = blocks.A @ ref.accel[1:-1]
    hard = slice(0, blocks.p + blocks.mC)
    assert np.max(np.maximum(v[hard] - upper[hard], lower[hard] - v[hard])) > 1e-10
    values = certify(blocks, zp, lower, upper, relaxed, cs, scale).values
    skip = 1 if relaxed and blocks.mC else 0
    assert not lex_worse(values[skip:], list(ref.levels.values()))
