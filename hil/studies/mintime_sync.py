"""Coordinated minimum-time law for the steering-reconfiguration study (``python -m hil.studies.reconfig``).

Not a firmware law (not in ``LAW_FACTORIES``): the firmware flies :class:`MintimeLaw`, which
plans each axis at its own limit. This variant plans roll and pitch together along the error
axis, with the authority the current steering angles give there, so a steering configuration
that puts more authority on that axis shortens the plan.
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence, Sequence

from firmware_py.config import MintimeConfig, RobotParams
from firmware_py.control.base import LawState, Reference
from firmware_py.control.mintime import SEGMENTS, MintimeLaw, MintimeState
from firmware_py.model import AxisModel
from firmware_py.steering import authority_j1_rad_s2


class CoordinatedMintimeState(MintimeState):
    """:class:`MintimeState` plus the authority the plan was made with (rad/s²)."""

    __slots__ = ("authority",)

    def __init__(self) -> None:
        super().__init__()
        self.authority = 0.0

    def _copy_into(self, c: MintimeState) -> None:
        super()._copy_into(c)
        if isinstance(c, CoordinatedMintimeState):
            c.authority = self.authority


class CoordinatedMintimeLaw(MintimeLaw):
    """Eigenaxis variant for steering reconfiguration: roll and pitch planned together.

    From rest, per-axis bang-bang with accelerations a_i = accel_fraction · k · |e_i| (e the unit
    roll/pitch error, k = :func:`firmware_py.steering.authority_j1_rad_s2` at the measured steering
    angles and the model's J1) makes both axes switch and arrive together, 2 sqrt(|x0| / (accel_fraction k)):
    the demanded torque stays on ±J1 ⊙ e, the one direction the authority is computed for, so a
    steering configuration that puts more authority on the error axis shortens the plan. Yaw keeps
    its per-axis plan. Each axis' acceleration is floored at ``floor_fraction`` of its per-axis
    value (an axis without error still needs some authority to cancel its rate). While the joints
    move, the law replans when the authority along the planned axis has grown by ``replan_gain``
    (checked before the per-axis law's own tracking thresholds, at the same time).
    ``box_nm``: the per-axis body-torque limit included in k (inf: hub limits only).
    """

    name = "mintime_sync"

    def __init__(self, cfg: MintimeConfig, robot: RobotParams, period_s: float, box_nm: float | None = None,
                 replan_gain: float = 0.05, floor_fraction: float = 0.25) -> None:
        super().__init__(cfg, robot, period_s)
        self.box_nm = robot.body_torque_limit_nm if box_nm is None else box_nm
        self.hub_limit_nm = robot.hub_torque_limit_nm
        self.replan_gain = replan_gain
        self.floor_fraction = floor_fraction

    def new_state(self) -> CoordinatedMintimeState:
        return CoordinatedMintimeState()

    def plan_accels(self, x: Sequence[float], target: Sequence[float], model: AxisModel,
                    st: MintimeState) -> None:
        if not isinstance(st, CoordinatedMintimeState):
            raise TypeError(f"law {self.name}: expected a CoordinatedMintimeState (law.new_state()), "
                            f"found {type(st).__name__}")
        ex, ey = x[0] - target[0], x[1] - target[1]
        n = math.hypot(ex, ey)
        for i in range(3):
            st.accel[i] = self.plan_accel(model, i)
        if not n > 1e-9:
            st.authority = 0.0
            return
        d, j1 = model.delta_rad, model.j1
        k = authority_j1_rad_s2(d[0], d[1], j1[0], j1[1], self.hub_limit_nm, ex / n, ey / n, self.box_nm)
        st.authority = k
        f = self.floor_fraction
        for i, e in ((0, ex), (1, ey)):
            a = self.accel_fraction * k * abs(e) / n
            lo = f * st.accel[i]
            st.accel[i] = a if a > lo else lo

    def needs_replan(self, model: AxisModel, st: CoordinatedMintimeState) -> bool:
        """The authority along the planned roll/pitch axis grew by more than ``replan_gain``."""
        ex, ey = st.seg_x[0], st.seg_x[SEGMENTS]
        n = math.hypot(ex, ey)
        if not (n > 1e-9 and st.authority > 0.0):
            return False
        d, j1 = model.delta_rad, model.j1
        k = authority_j1_rad_s2(d[0], d[1], j1[0], j1[1], self.hub_limit_nm, ex / n, ey / n, self.box_nm)
        return k > st.authority * (1.0 + self.replan_gain)

    def step(self, x: Sequence[float], xdot: Sequence[float], ref: Reference, model: AxisModel,
             st: LawState, out: MutableSequence[float]) -> None:
        """:meth:`MintimeLaw.step`, replanning first (at this step's time) when the authority grew.
        A plan made in this step already has the current authority, so this is the same as
        checking it together with the tracking thresholds."""
        if isinstance(st, CoordinatedMintimeState) and st.planned and st.target[0] == ref.x[0] \
                and st.target[1] == ref.x[1] and st.target[2] == ref.x[2] and self.needs_replan(model, st):
            self.replan(x, xdot, ref.x, model, st, st.k * self.period_s)
        super().step(x, xdot, ref, model, st, out)
