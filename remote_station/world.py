"""The remote arm as a pymunk rigid-body world, with a wall for its end effector to meet.

The arm is the same two-link planar arm as :mod:`teleop.shared.model.arm` (Euler-Lagrange model), built from
two pymunk bodies and two pivot joints, so the remote side is simulated by an independent
physics engine rather than by the model its controller believes. Conventions are those of
:mod:`teleop.shared.model.arm`:

* Vertical plane, base frame = pymunk world frame: x horizontal, y up, base at the origin,
  gravity ``(0, -arm.gravity)`` (m/s^2).
* ``q1`` is the angle of link 1 from the horizontal, ``q2`` the angle of link 2 relative to
  link 1 (rad). The pymunk body angles are ``q1`` and ``q1 + q2``; both are continuous (never
  wrapped), so ``q`` read back here is continuous too.
* Joint torques ``tau`` (N m) act between adjacent bodies: ``tau1`` on link 1 against the
  fixed base, ``tau2`` on link 2 against link 1 (so link 1 receives ``tau1 - tau2``).
* Plant (docs/PAPER.md, eq. 1): ``M q'' + C q' + g = tau_r - tau_e`` with
  ``tau_e = -J(q)^T F``, where ``F`` is the force of the wall ON the end effector (N, world
  frame). :attr:`ArmWorld.tau_e` is that torque.

The wall (:class:`~teleop.shared.core.scenario.WallParams`, a scenario's ``[wall]``) is a plane
normal to x: its face is at ``x = wall.x`` and faces
-x; the wall occupies ``x >= wall.x`` for ``y_min <= y <= y_max``. It is modelled as a static box
(a solid slab ``_WALL_DEPTH`` deep behind the face) rather than a bare segment, so a fast end
effector can never tunnel through it and be pushed out on the far side. The end effector is a
circle of radius ``ee_radius`` centred on the tip of link 2; it is the only collision shape of
the arm (the links carry no shapes, so they cannot collide with each other or with the wall).

Solver settings (the defaults of :class:`WorldParams`, chosen with the cross-validation and
contact tests in ``tests/test_world.py`` and the costs from ``tools/bench_world.py``):

* ``substeps = 2``: each :meth:`ArmWorld.step` (1 ms in the stations) is two pymunk steps of
  0.5 ms. pymunk integrates with semi-implicit Euler, first order in the step: against an RK4
  reference, free and torque-driven swings over 0.5 s stay within ~4 mrad with 1 substep,
  ~2 mrad with 2 and ~1 mrad with 4 (the test's bound is 10 mrad); over 10 s of free swing the
  energy stays within 0.25 % with 2 substeps (0.8 % with 1). A hard push (300 N) into the wall
  penetrates 3.1 mm at impact with 1 substep, 1.1 mm with 2, 0.15 mm with 4. A substep costs
  ~2.5 us free and ~4.5 us in contact (the post-solve callback that reads the impulse), so
  2 substeps keep a 1 ms world step under the 15 us budget with margin; 4 do not in contact.
* ``iterations = 10`` (pymunk's default): solver passes per substep. More passes changed the
  cross-validation error by less than 1e-6 rad (warm starting makes the two joints converge)
  and cost ~0.3 us per substep.
* Joint stiffness: pymunk's pivot joints are velocity-level constraints; the position error
  that integration leaves (the joint anchors drift apart along the circle a link turns on) is
  corrected by a bias velocity, a fraction ``1 - exp(-joint_error_rate * h)`` of the error per
  substep of length ``h`` (pymunk ``error_bias = exp(-joint_error_rate)``, the fraction of the
  error left after one second). pymunk's default, ``0.9**60``, i.e. a rate of 6.3/s, let the
  joints stretch by ~1-2 mm in fast swings and the stretched joints lost 4-12 % of the
  energy in 10 s of free swing. ``joint_error_rate = 500`` /s (22 % of the error per 0.5 ms
  substep) keeps the joint gaps to a few hundredths of a mm and the energy within 0.25 %; rates above
  ~745 /s underflow ``exp`` and mean full correction in every substep (still stable here).
  ``joint_max_bias`` (m/s) caps the correction speed; unbounded as in pymunk.
* Contact: ``collision_slop = 2e-4`` m is the overlap pymunk tolerates without pushing the
  shapes apart (its default 0.1 is meant for pixels: 10 cm here). A resting contact therefore
  sits at about ``collision_slop`` of penetration (so it never flickers on and off), and any
  larger overlap is removed at ``collision_error_rate = 50`` /s (pymunk default 6.3/s). pymunk
  removes overlap with separate "bias" velocities that do not feed the real ones, so a faster
  rate adds no energy.
* Friction and elasticity: pymunk multiplies the two shapes' coefficients, so the end
  effector shape has friction 1 and elasticity 1 and the wall's values are the effective ones.

Everything is deterministic: the same inputs give bit-identical states (no threads, no sleep,
no randomness).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import pymunk
from teleop.shared.config import check, field_spec
from teleop.shared.core.scenario import WallParams
from teleop.shared.model.arm import ArmParams, Vec2, jacobian

__all__ = ["ArmWorld", "WallParams", "WorldParams"]

_EE_COLLISION_TYPE = 1
_WALL_COLLISION_TYPE = 2
_ARM_GROUP = 1  # shape filter group of the arm's shapes: they never collide with each other
_WALL_DEPTH = 10.0  # m, depth of the solid slab behind the wall face (far beyond any reach)


@dataclass(frozen=True, slots=True)
class WorldParams:
    """Settings of the pymunk world (see the module docstring for why these defaults)."""

    substeps: int = field_spec(2, ge=1, help="pymunk steps per ArmWorld.step")
    ee_radius: float = field_spec(0.02, unit="m", gt=0.0, help="radius of the end-effector collision circle")
    wall: WallParams | None = field_spec(None, help="the wall, or None for free space")
    iterations: int = field_spec(10, ge=1, help="pymunk solver iterations per substep")
    collision_slop: float = field_spec(2e-4, unit="m", ge=0.0, help="contact overlap tolerated without correction")
    collision_error_rate: float = field_spec(50.0, unit="1/s", gt=0.0, help="rate at which larger overlap is "
        "removed; pymunk collision_bias = exp(-rate)")  # fmt: skip
    joint_error_rate: float = field_spec(500.0, unit="1/s", gt=0.0, help="rate at which pivot-joint error is "
        "removed; pymunk error_bias = exp(-rate) on both joints")  # fmt: skip
    joint_max_bias: float = field_spec(math.inf, unit="m/s", gt=0.0, allow_inf=True, help="largest joint "
        "error-correction speed (may be inf)")  # fmt: skip

    def __post_init__(self) -> None:
        check(self)


class ArmWorld:
    """A pymunk world holding the two-link arm and (optionally) the wall.

    Args:
        arm: physical parameters; masses and moments are given to pymunk as they are (link i:
            mass ``m_i``, moment ``I_i`` about its centre of mass at ``lc_i`` along the link).
        q0: initial joint positions (rad), shape (2,).
        dq0: initial joint velocities (rad/s), shape (2,).
        params: world settings (keyword-only).

    After each :meth:`step`, :attr:`contact_force` is the force of the wall on the end
    effector averaged over the step (N, world frame), :attr:`in_contact` says whether pymunk
    had a contact between end effector and wall in any substep of the step, and
    :attr:`contact_point` (m, world frame) and :attr:`penetration` (m, >= 0) give the point of
    the wall nearest to the end-effector centre and the circle's overlap with the wall at the
    end of the step (None and 0 when not ``in_contact``).
    """

    __slots__ = (
        "arm",
        "params",
        "space",
        "link1",
        "link2",
        "ee_shape",
        "wall_shape",
        "time",
        "_tip",
        "_imp_x",
        "_imp_y",
        "_touched",
        "_force",
        "_in_contact",
        "_substeps",
        "_bodies",
    )

    def __init__(
        self,
        arm: ArmParams,
        q0: Vec2,
        dq0: Vec2 = (0.0, 0.0),
        *,
        params: WorldParams | None = None,
    ) -> None:
        if params is None:
            params = WorldParams()
        for name, vec in (("q0", q0), ("dq0", dq0)):
            if len(vec) != 2 or not all(math.isfinite(v) for v in vec):
                raise ValueError(f"ArmWorld: {name} must be two finite numbers, got {vec!r}")
        self.arm = arm
        self.params = params
        self.time = 0.0  # s, simulated time since construction

        space = pymunk.Space()
        space.gravity = (0.0, -arm.gravity)
        space.iterations = params.iterations
        space.collision_slop = params.collision_slop
        space.collision_bias = math.exp(-params.collision_error_rate)
        self.space = space

        q1, q2 = float(q0[0]), float(q0[1])
        w1, w2 = float(dq0[0]), float(dq0[0]) + float(dq0[1])
        a2 = q1 + q2
        c1, s1, c2, s2 = math.cos(q1), math.sin(q1), math.cos(a2), math.sin(a2)

        link1 = pymunk.Body(arm.m1, arm.I1)
        link1.position = (arm.lc1 * c1, arm.lc1 * s1)
        link1.angle = q1
        link1.velocity = (-w1 * arm.lc1 * s1, w1 * arm.lc1 * c1)
        link1.angular_velocity = w1

        elbow = (arm.l1 * c1, arm.l1 * s1)
        elbow_v = (-w1 * arm.l1 * s1, w1 * arm.l1 * c1)
        link2 = pymunk.Body(arm.m2, arm.I2)
        link2.position = (elbow[0] + arm.lc2 * c2, elbow[1] + arm.lc2 * s2)
        link2.angle = a2
        link2.velocity = (elbow_v[0] - w2 * arm.lc2 * s2, elbow_v[1] + w2 * arm.lc2 * c2)
        link2.angular_velocity = w2
        self.link1, self.link2 = link1, link2
        self._bodies = (link1, link2)

        base_joint = pymunk.PivotJoint(space.static_body, link1, (0.0, 0.0), (-arm.lc1, 0.0))
        elbow_joint = pymunk.PivotJoint(link1, link2, (arm.l1 - arm.lc1, 0.0), (-arm.lc2, 0.0))
        for joint in (base_joint, elbow_joint):
            joint.error_bias = math.exp(-params.joint_error_rate)
            joint.max_bias = params.joint_max_bias
            joint.collide_bodies = False

        self._tip = arm.l2 - arm.lc2  # end effector along link 2 from its centre of mass (m)
        ee = pymunk.Circle(link2, params.ee_radius, (self._tip, 0.0))
        ee.friction = 1.0  # pymunk multiplies coefficients: the wall's values are effective
        ee.elasticity = 1.0
        ee.collision_type = _EE_COLLISION_TYPE
        ee.filter = pymunk.ShapeFilter(group=_ARM_GROUP)
        self.ee_shape = ee
        space.add(link1, link2, base_joint, elbow_joint, ee)

        self.wall_shape: pymunk.Poly | None = None
        wall = params.wall
        if wall is not None:
            x0, x1 = wall.x, wall.x + _WALL_DEPTH
            box = [(x0, wall.y_min), (x1, wall.y_min), (x1, wall.y_max), (x0, wall.y_max)]
            shape = pymunk.Poly(space.static_body, box)
            shape.friction = wall.friction
            shape.elasticity = wall.elasticity
            shape.collision_type = _WALL_COLLISION_TYPE
            space.add(shape)
            self.wall_shape = shape
            space.on_collision(_EE_COLLISION_TYPE, _WALL_COLLISION_TYPE, post_solve=self._on_post_solve)

        self._substeps = params.substeps
        self._imp_x = 0.0
        self._imp_y = 0.0
        self._touched = False
        self._force: Vec2 = (0.0, 0.0)
        self._in_contact = False

    # -- simulation -----------------------------------------------------------------------

    def _on_post_solve(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        # The handler orders the shapes (end effector, wall); total_impulse is then the impulse
        # applied to the first shape's body: the wall's push on the end effector (world frame).
        impulse = arbiter.total_impulse
        self._imp_x += impulse.x
        self._imp_y += impulse.y
        self._touched = True

    def step(self, tau: Vec2, dt: float) -> None:
        """Advance the world by ``dt`` seconds in ``params.substeps`` equal pymunk steps.

        Args:
            tau: joint torques (N m), shape (2,), held constant over the step.
            dt: step length (s), finite and > 0.
        """
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"ArmWorld.step: dt must be finite and > 0, got {dt}")
        tau1, tau2 = float(tau[0]), float(tau[1])
        t1 = tau1 - tau2
        h = dt / self._substeps
        link1, link2 = self._bodies
        space = self.space
        self._imp_x = 0.0
        self._imp_y = 0.0
        self._touched = False
        for _ in range(self._substeps):
            # pymunk clears body forces and torques after every step: reapply them.
            link1.torque = t1
            link2.torque = tau2
            space.step(h)
        self.time += dt
        if self._touched:
            self._force = (self._imp_x / dt, self._imp_y / dt)
            self._in_contact = True
        else:
            self._force = (0.0, 0.0)
            self._in_contact = False

    def _contact_geometry(self) -> tuple[Vec2, float]:
        """Nearest point of the wall to the end-effector centre, and the circle's overlap (m).

        Computed on demand from the current pose rather than read from pymunk's contact point
        set in the callback (~3 us a call); on the flat face it is the point pymunk reports on
        the wall's surface.
        """
        wall = self.params.wall
        assert wall is not None  # contacts only exist when there is a wall
        cx, cy = self.ee_position
        r = self.params.ee_radius
        x0 = wall.x
        py = min(max(cy, wall.y_min), wall.y_max)
        if cx >= x0 and py == cy:  # centre inside the slab: the face is the nearest exit
            return (x0, cy), r + (cx - x0)
        px = min(max(cx, x0), x0 + _WALL_DEPTH)
        d = math.hypot(cx - px, cy - py)
        return (px, py), max(0.0, r - d)

    # -- read-back ------------------------------------------------------------------------

    @property
    def q(self) -> Vec2:
        """Joint positions (rad): (angle of link 1, angle of link 2 - angle of link 1)."""
        a1 = self.link1.angle
        return (a1, self.link2.angle - a1)

    @property
    def dq(self) -> Vec2:
        """Joint velocities (rad/s)."""
        w1 = self.link1.angular_velocity
        return (w1, self.link2.angular_velocity - w1)

    @property
    def ee_position(self) -> Vec2:
        """Centre of the end-effector circle (m, world frame), from pymunk's link-2 pose."""
        body = self.link2
        p = body.position
        a = body.angle
        tip = self._tip
        return (p.x + tip * math.cos(a), p.y + tip * math.sin(a))

    @property
    def contact_force(self) -> Vec2:
        """Force of the wall on the end effector (N, world frame), averaged over the last step.

        Exactly ``(0.0, 0.0)`` when there was no contact during the step. In contact its x
        component is negative (the wall pushes toward -x).
        """
        return self._force

    @property
    def in_contact(self) -> bool:
        """Whether the end effector touched the wall during the last step."""
        return self._in_contact

    @property
    def contact_point(self) -> Vec2 | None:
        """Point of the wall nearest to the end-effector centre (m, world frame) at the end of
        the last step; None when not :attr:`in_contact`."""
        if not self._in_contact:
            return None
        return self._contact_geometry()[0]

    @property
    def penetration(self) -> float:
        """Overlap of the end-effector circle with the wall at the end of the last step
        (m, >= 0); 0 when not :attr:`in_contact`."""
        if not self._in_contact:
            return 0.0
        return self._contact_geometry()[1]

    @property
    def tau_e(self) -> Vec2:
        """Torque the arm exerts on the environment (N m): ``tau_e = -J(q)^T F`` (eq. 1).

        ``J`` is the Jacobian of the end-effector point (the circle's centre) and ``F`` is
        :attr:`contact_force`. The friction part of ``F`` acts on the circle's rim, ``ee_radius``
        from that point, so the true joint load also holds its moment ``ee_radius * F_t`` on
        both joints, which this (the paper's) definition leaves out: 0.06 N m for 3 N of
        friction at the default 2 cm radius, zero on a frictionless or purely normal contact.
        """
        fx, fy = self._force
        if fx == 0.0 and fy == 0.0:
            return (0.0, 0.0)
        (j11, j12), (j21, j22) = jacobian(self.arm, self.q)
        return (-(j11 * fx + j21 * fy), -(j12 * fx + j22 * fy))
