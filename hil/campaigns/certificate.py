"""The oracle's certificate: an omniscient planner flies the throw on the campaign's own plant.

:mod:`hil.campaigns.feasibility` bounds what physics allows from above (a relaxation: ``feasible
= false`` proves that no law lands the throw). This module bounds it from below: a planner that
knows the true state, the true inertia and the time to impact, with no sensor noise and no
latency, picks the hub torques by the linear program of :mod:`hil.campaigns.plan_lp`
and flies them as a receding-horizon controller on :class:`hil.robot.body.SimRobot` — the plant
the campaign's lockstep HIL flies, built from the same scenario features (rigid body, wheel
momentum, the wheel-speed limit and torque–speed curve, the actuator lag, the true inertia).
Every ``replan_s`` it re-solves from the plant's true state, linearising along the previous plan's
inputs; the first plan starts from a saturated feedback's nominal and from a coasting one (three
linearise-and-solve passes each), and a replan whose plan, flown on the planner's nonlinear model,
misses the band also tries the feedback nominal; the plan kept is the one that flown on the model
ends with the least tilt (:func:`hil.campaigns.plan_lp.feedback_nominal`).

Hub torques only, by default. With steering dynamics off (the campaign's robots, as the paper's
model) the steering joints' yaw torque acts on the body with nothing reacting to it, an external
torque: applied while the body is tilted it removes horizontal angular momentum, which the real
robot's steering (its reaction goes into the wheel modules, which stop at the joint limits) cannot.
A planner given it (``steering=True``) lands throws that exceed the wheels' momentum — e.g. level,
4 rad/s of pitch, momentum_ratio 1.09, which the relaxation rules out — so it would certify an
artefact of the model; the hubs-only certificate is what the robot's physics allows.

``feasible_plan`` = the flown |roll|, |pitch| at impact are within the band: a control exists, so
the throw is physically landable. The converse does not hold: a throw the planner does not land
may still be landable (the LP is a linearisation, its inputs are held per interval, it replans
only every ``replan_s``). The planner starts at the release (``Throw.release_s``: the robot is
held before it, and no law acts earlier); the firmware's own control start (its free-fall
detection, ~33 ms after the release) is part of what the firmware has to beat.

``rest_rate_rad_s`` (the T-agnostic certificate, ``feasible_plan_rest``): the planner above knows
the time to impact and may pass through level at impact while still turning; the firmware has no
height sensor, so its landing must not depend on when the impact comes. The same planner, flown
the same way, then asks for level AND at rest over the last ``hold_s`` before impact — at every
plan node in [T − hold_s, T] |φ|, |θ| ≤ band and |p|, |q| ≤ rest_rate_rad_s (the LP's worst value
with the rates weighted by band / rest_rate_rad_s, :func:`hil.campaigns.plan_lp.solve_plan`) —
and certifies the throw when the flown trajectory does so: the plant's |roll|, |pitch| ≤ band
and |p|, |q| ≤ rest_rate_rad_s at every replan in that window, the last 0.1 ms before impact, and
the attitude at impact. A body at rest in the band is landable whenever the impact comes in the
window, and the hold makes "at rest" more than a rate passing through zero (with yaw rate and
wheel momentum the gyroscopic torque r·h_w moves p, q at once: the hold asks the wheels to carry it).
The defaults: 0.05 rad/s drifts 0.29° over the 0.1 s hold, a sixth of the 1° band, and 0.1 s is
2.5 replans (what a window has to be to be flown, not one node); a stricter throw than ``feasible_plan``
asks for, so a rest-certified throw should also be plan-certified (the tests check it on draws).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from firmware_py.config import RobotParams
from firmware_py.model import j1_kgm2
from hil.campaigns.plan_lp import (
    N_U,
    Plan,
    PlanModel,
    axles,
    feedback_nominal,
    linearise,
    rollout,
    solve_plan,
)
from hil.robot.body import RobotFeatures, SimRobot, Throw

REPLAN_S = 0.04             # receding horizon: a new plan from the true state every 40 ms
MAX_INTERVALS = 12          # plan intervals to impact: the first one replan_s, the rest equal
FIRST_PASSES = 3            # linearise-and-solve passes of the first plan, from each of two nominals
MIN_PLAN_S = 0.002          # closer to impact the last plan's input is held
REST_RATE_RAD_S = 0.05      # the rest certificate's |p|, |q| bound (module docstring)
REST_HOLD_S = 0.1           # ... held over this window before impact
_LAST_SAMPLE_S = 1e-4       # rest mode: the flight is sampled this long before impact


@dataclass(frozen=True)
class PlanVerdict:
    """What the planner's flight showed."""

    feasible_plan: bool          # landed within the band: the throw is certified landable
    plan_tilt_deg: float         # worst |roll|, |pitch| of the flight at impact
    plan_peak_wheel_rad_s: float  # largest hub speed relative to the body (at the replans and impact)
    solves: int                  # linear programs solved
    lp_failures: int             # of them without a solution (the previous plan's input was held)
    max_plan_torque_nm: float    # largest |hub torque| any plan asked for
    max_plan_speed_rad_s: float  # largest predicted |relative hub speed| of any plan
    cpu_s: float
    # rest mode: worst |p|, |q| flown over the hold window (plan_tilt_deg: the worst tilt there); else nan
    plan_rate_rad_s: float = math.nan


def plan_model(robot: SimRobot, steering: bool = False) -> PlanModel:
    """The planner's model of ``robot``: its true inertia, spin inertia and limits at its steering;
    ``steering``: the steering joints' yaw torque too (module docstring: off by default)."""
    d = robot.delta_rad
    j1 = j1_kgm2(robot.true_p, d[0], d[1])
    yaw = 4.0 * robot.p.steer_torque_limit_nm if steering and not robot.f.steering_dynamics else 0.0
    return PlanModel(j1_kgm2=j1, j_spin_kgm2=robot.j_spin, axles=axles(d[0], d[1]),
                     hub_torque_nm=robot.tau_max_hub, yaw_torque_nm=yaw,
                     wheel_speed_limit_rad_s=robot.omega_lim if robot.f.speed_limit else 0.0)


def _grid(remaining_s: float, replan_s: float, max_intervals: int) -> np.ndarray:
    """Intervals to impact: the first ``replan_s`` (or what remains), the rest equal, at most
    ``max_intervals`` in all."""
    h0 = min(replan_s, remaining_s)
    rest = remaining_s - h0
    n_rest = min(max_intervals - 1, math.ceil(rest / replan_s - 1e-9)) if rest > 1e-9 else 0
    return np.array([h0] + [rest / n_rest] * n_rest) if n_rest > 0 else np.array([h0])


def _rest_grid(remaining_s: float, replan_s: float, max_intervals: int, hold_s: float
               ) -> tuple[np.ndarray, int]:
    """Intervals to impact with a node at T − hold_s (the hold window split into ceil(hold_s /
    replan_s) equal intervals), and the index of the first node of the window (≥ 1: node 0 is now)."""
    pre = remaining_s - hold_s
    n_hold = max(1, math.ceil(hold_s / replan_s - 1e-9))
    if pre <= 1e-9 or max_intervals <= n_hold:
        return _grid(remaining_s, replan_s, max_intervals), 1
    head = _grid(pre, replan_s, max_intervals - n_hold)
    return np.concatenate((head, np.full(n_hold, hold_s / n_hold))), len(head)


def _worst(z: np.ndarray, hold_from: int | None, rate_weight_s: float) -> float:
    """The LP's objective on a flown model trajectory: the tilt at impact, or (rest) the worst of
    |φ|, |θ|, w |p|, w |q| over nodes ≥ hold_from."""
    if hold_from is None:
        return max(abs(float(z[-1, 0])), abs(float(z[-1, 1])))
    tail = z[hold_from:]
    return float(max(np.max(np.abs(tail[:, 0:2])), rate_weight_s * np.max(np.abs(tail[:, 2:4]))))


def _shifted(prev: tuple[float, np.ndarray, np.ndarray] | None, t_s: float, h_s: np.ndarray) -> np.ndarray:
    """The previous plan's inputs at the start of each new interval (zero without one)."""
    u = np.zeros((len(h_s), N_U))
    if prev is None:
        return u
    t_prev, h_prev, u_prev = prev
    edges = t_prev + np.cumsum(h_prev)
    starts = t_s + np.concatenate(([0.0], np.cumsum(h_s)[:-1]))
    idx = np.minimum(np.searchsorted(edges, starts + 1e-9, side="right"), len(h_prev) - 1)
    return u_prev[idx].copy()


def _best_plan(z0: Sequence[float], starts: Sequence[np.ndarray], passes: int, h: np.ndarray,
               model: PlanModel, hold_from: int | None = None, rate_weight_s: float = 0.0
               ) -> tuple[Plan | None, float, int, int]:
    """Linearise-and-solve ``passes`` times from each nominal in ``starts``; the plan whose inputs,
    flown on the (nonlinear) model, end with the least tilt (``hold_from``: the least :func:`_worst`);
    with that value, LPs solved, LPs failed."""
    best: Plan | None = None
    best_tilt = math.inf
    n_lp = n_bad = 0
    rest = hold_from is not None
    for ubar in starts:
        for _ in range(passes):
            got = solve_plan(linearise(z0, ubar, h, model), model, rest=rest, rate_weight_s=rate_weight_s,
                             hold_from=hold_from)
            n_lp += 1
            if not got.ok:
                n_bad += 1
                break
            tilt = _worst(rollout(z0, got.u, h, model), hold_from, rate_weight_s)
            if tilt < best_tilt:
                best, best_tilt = got, tilt
            ubar = got.u
    return best, best_tilt, n_lp, n_bad


def certify_throw(p: RobotParams, features: RobotFeatures, throw: Throw, x0_rad: Sequence[float],
                  rates0_rad_s: Sequence[float], band_rad: float, *, replan_s: float = REPLAN_S,
                  max_intervals: int = MAX_INTERVALS, steering: bool = False,
                  trace: list[tuple[PlanModel, Plan]] | None = None,
                  rest_rate_rad_s: float | None = None, hold_s: float = REST_HOLD_S,
                  flight: list[tuple[float, list[float]]] | None = None) -> PlanVerdict:
    """Fly the throw with the planner (module docstring); ``p`` is the configured robot, ``features``
    the scenario's (its ``inertia_scale`` is the truth the planner knows). ``steering``: plan the
    steering joints' yaw torque too. ``trace`` collects every plan flown (the tests check their limits).
    ``rest_rate_rad_s``: the rest certificate (level and |p|, |q| ≤ it over the last ``hold_s``).
    ``flight`` collects (time, plant state) at every step's start (the tests recompute the verdict)."""
    rest = rest_rate_rad_s is not None
    w_s = band_rad / rest_rate_rad_s if rest_rate_rad_s else 0.0
    cpu0 = time.process_time()
    robot = SimRobot(p, replace(features), throw, list(x0_rad), list(rates0_rad_s))
    model = plan_model(robot, steering)
    speed_rows = model.speed_rows()
    t_imp = throw.impact_time_s
    robot.advance(throw.release_s)            # held: no torque before the release
    t = throw.release_s
    prev: tuple[float, np.ndarray, np.ndarray] | None = None
    solves = fails = 0
    peak_w = max(abs(v) for v in robot.wheel_speed_rad_s())
    max_tau = max_pred = 0.0
    cmd = [0.0] * 3
    rest_tilt = rest_rate = 0.0           # rest mode: the worst flown |roll|, |pitch|, |p|, |q| in the window
    while not robot.landed:
        remaining = t_imp - t
        dt = min(replan_s, remaining)
        if flight is not None:
            flight.append((t, list(robot.state)))
        if rest and remaining <= hold_s + 1e-9:
            s = robot.state
            rest_tilt = max(rest_tilt, abs(s[0]), abs(s[1]))
            rest_rate = max(rest_rate, abs(s[3]), abs(s[4]))
        hold_from: int | None = None
        if remaining > MIN_PLAN_S:
            if rest:
                h, hold_from = _rest_grid(remaining, replan_s, max_intervals, hold_s)
            else:
                h = _grid(remaining, replan_s, max_intervals)
            dt = float(h[0])
            s = robot.state
            # pair spins: hubs j and j+2 turn with opposite torques, w_j = (w_j − w_{j+2}) / 2
            z0 = [s[0], s[1], s[3], s[4], s[5], 0.5 * (s[6] - s[8]), 0.5 * (s[7] - s[9])]
            starts = [_shifted(prev, t, h)] if prev is not None else [feedback_nominal(z0, h, model),
                                                                        np.zeros((len(h), N_U))]
            passes = 1 if prev is not None else FIRST_PASSES
            plan, tilt, n_lp, n_bad = _best_plan(z0, starts, passes, h, model, hold_from, w_s)
            if prev is not None and tilt > band_rad:
                # the previous plan's inputs no longer lead upright: also try the feedback nominal
                alt, alt_tilt, m_lp, m_bad = _best_plan(z0, [feedback_nominal(z0, h, model)], 1, h, model,
                                                        hold_from, w_s)
                n_lp, n_bad = n_lp + m_lp, n_bad + m_bad
                if alt is not None and alt_tilt < tilt:
                    plan = alt
            solves += n_lp
            fails += n_bad
            if plan is not None:
                prev = (t, h, plan.u)
                if trace is not None:
                    trace.append((model, plan))
                cmd = [float(v) for v in plan.u[0]]
                max_tau = max(max_tau, float(np.max(np.abs(plan.u[:, :2]))))
                max_pred = max(max_pred, float(np.max(np.abs(plan.z @ speed_rows.T))))
            elif prev is not None:
                cmd = [float(v) for v in _shifted(prev, t, h)[0]]
        robot.tau_cmd_nm[0:4] = [cmd[0], cmd[1], -cmd[0], -cmd[1]]
        robot.tau_cmd_nm[4:8] = [cmd[2] / 4.0] * 4
        step = dt if dt < remaining - 1e-9 else remaining + 1e-3     # the last step crosses the impact
        if rest and step > remaining and remaining > 2.0 * _LAST_SAMPLE_S:
            step = remaining - _LAST_SAMPLE_S         # sample the rates just before the impact stops the body
        robot.advance(step)
        t += step
        peak_w = max(peak_w, max(abs(v) for v in robot.wheel_speed_rad_s()))
    at = robot.attitude_at_impact_rad
    assert at is not None
    tilt = max(abs(at[0]), abs(at[1]))
    if rest_rate_rad_s is not None:
        tilt = max(tilt, rest_tilt)
        return PlanVerdict(feasible_plan=tilt <= band_rad and rest_rate <= rest_rate_rad_s,
                           plan_tilt_deg=math.degrees(tilt), plan_peak_wheel_rad_s=peak_w, solves=solves,
                           lp_failures=fails, max_plan_torque_nm=max_tau, max_plan_speed_rad_s=max_pred,
                           cpu_s=time.process_time() - cpu0, plan_rate_rad_s=rest_rate)
    return PlanVerdict(feasible_plan=tilt <= band_rad, plan_tilt_deg=math.degrees(tilt),
                       plan_peak_wheel_rad_s=peak_w, solves=solves, lp_failures=fails,
                       max_plan_torque_nm=max_tau, max_plan_speed_rad_s=max_pred,
                       cpu_s=time.process_time() - cpu0)


__all__ = ["MAX_INTERVALS", "REPLAN_S", "REST_HOLD_S", "REST_RATE_RAD_S", "PlanVerdict", "certify_throw",
           "plan_model"]
