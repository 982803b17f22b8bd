"""The baseline a user would write in an afternoon: OMPL's own C++ RRTConnect over python-fcl.

Same inputs as the service (the frame, its camera, the full start state) and
the same kind of occupancy (the service's perception of that frame), but none
of the service's planning machinery: a ``StateValidityChecker`` that poses
the collision meshes with FK and asks python-fcl about every pair, OMPL's
default ``DiscreteMotionValidator`` (its default resolution, 1% of the space's
extent), ``RRTConnect`` with its default range and OMPL's ``PathSimplifier``
(``simplifySolution``). Used as a baseline row by ``benchmarks.e2e_safety``.

    peer = PeerPlanner.from_frame(depth_m, camera, start_state)
    path = peer.plan(start_arm, goal_arm, budget=0.5, seed=0)   # (M, 7) or None
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import fcl
import numpy as np
from ompl import base as ob
from ompl import geometric as og

from service.camera import Camera
from service.perception import perceive
from service.robot import ARM_BODIES, WORLD_BODIES, Robot, RobotState, load_robot
from service.scene import bvh_model


@dataclass
class PeerResult:
    path: np.ndarray | None  # (M, 7) radians, or None
    planning_time: float
    states_checked: int


class PeerPlanner:
    """python-fcl validity of the right arm against the perceived voxels and the rest of the robot."""

    def __init__(self, robot: Robot, scene, state: RobotState):
        self.robot = robot
        self.state = state
        self.manager, self._objs = scene.fcl_manager()
        self.arm = [fcl.CollisionObject(bvh_model(robot.body_meshes[robot.mesh_key(b, state)]), fcl.Transform())
                    for b in ARM_BODIES]
        poses = robot.body_poses(state)
        self.world = {}
        for name in WORLD_BODIES:
            mesh = robot.body_meshes[robot.mesh_key(name, state)]
            p = poses[name]
            self.world[name] = fcl.CollisionObject(bvh_model(mesh), fcl.Transform(p[:3, :3], p[:3, 3]))
        self.fingers = robot.finger_offsets(state)
        self.self_pairs = [(i, j) for i in range(len(ARM_BODIES)) for j in range(i + 1, len(ARM_BODIES))
                           if not robot.allowed(ARM_BODIES[i], ARM_BODIES[j])]
        self.world_pairs = [(i, n) for i in range(len(ARM_BODIES)) for n in WORLD_BODIES
                            if not robot.allowed(ARM_BODIES[i], n)]
        self.checked = 0

    @classmethod
    def from_frame(cls, depth_m: np.ndarray, camera: Camera, start: RobotState, robot: Robot | None = None):
        robot = robot or load_robot()
        seen = perceive(depth_m, camera, robot, start)
        return cls(robot, seen.scene(), start)

    def valid(self, q: np.ndarray) -> bool:
        self.checked += 1
        links = self.robot.fk(q)
        for i, obj in enumerate(self.arm):
            pose = links[i] if i < 7 else links[6] @ self.fingers[ARM_BODIES[i]]
            obj.setTransform(fcl.Transform(pose[:3, :3], pose[:3, 3]))
        req = fcl.CollisionRequest()
        if self._objs:
            for obj in self.arm:
                data = fcl.CollisionData(request=req)
                self.manager.collide(obj, data, fcl.defaultCollisionCallback)
                if data.result.is_collision:
                    return False
        for i, name in self.world_pairs:
            if fcl.collide(self.arm[i], self.world[name], req, fcl.CollisionResult()):
                return False
        for i, j in self.self_pairs:
            if fcl.collide(self.arm[i], self.arm[j], req, fcl.CollisionResult()):
                return False
        return True

    def plan(self, start: np.ndarray, goal: np.ndarray, budget: float, seed: int = 0) -> PeerResult:
        """OMPL RRTConnect + simplifySolution within ``budget`` seconds (simplification included)."""
        ompl_seed = int(seed) % (2**31 - 1) + 1
        from ompl import util as ou

        ou.RNG.setSeed(ompl_seed)
        lim = self.robot.joint_limits
        space = ob.RealVectorStateSpace(7)
        bounds = ob.RealVectorBounds(7)
        for i in range(7):
            bounds.setLow(i, float(lim[i, 0]))
            bounds.setHigh(i, float(lim[i, 1]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        ss.setStateValidityChecker(lambda s: self.valid(np.array([s[i] for i in range(7)])))
        ss.setPlanner(og.RRTConnect(ss.getSpaceInformation()))
        a, b = space.allocState(), space.allocState()
        for i in range(7):
            a[i], b[i] = float(start[i]), float(goal[i])
        ss.setStartAndGoalStates(a, b)
        t0 = time.perf_counter()
        self.checked = 0
        solved = ss.solve(float(budget))
        ok = bool(solved) and ss.haveExactSolutionPath()
        if ok:
            left = budget - (time.perf_counter() - t0)
            if left > 0:
                ss.simplifySolution(left)
            path = ss.getSolutionPath()
            out = np.array([[path.getState(k)[i] for i in range(7)] for k in range(path.getStateCount())])
        else:
            out = None
        return PeerResult(out, time.perf_counter() - t0, self.checked)
