"""The self-filter keeps what is not the robot: a ball just in front of the arm survives perception.

A camera 1.5 m from the arm looks straight at its upper or lower forearm; a 6 cm ball hangs on the
optical axis between them. Depth noise there is sigma ~ 4.5 mm, so a margin that fits the noise is
a few centimetres and the ball's voxels must be in the occupancy; a 10 cm margin takes the ball
for the robot and it vanishes (the mutations recorded in benchmarks/RESULTS.md).

* image filter (the default): the ball's back 2 cm in front of the arm's surface, so its readings
  are 2-8 cm nearer than the arm's at the same pixels; the depth band is ~3 cm at this range.
* radius filter (the 3-D fallback): the ball's back 7 cm from the arm; its margin is 3 cm + 2.5
  sigma ~ 4 cm here.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.camera import look_at, realsense_d435
from service.collision import CollisionChecker
from service.perception import PerceptionSettings, perceive
from service.scene import Scene, Sphere, translation
from trainer.render import render_depth_only
from trainer.worlds import World

from .engine_helpers import link_points, robot

EXTENDED = np.array([0.0, -0.5, 0.0, 0.5, 0.0, 0.5, 0.0])  # forearm and wrist in front of the robot
RADIUS = 0.03
GAP = {"image": 0.02, "radius": 0.07}  # metres from the ball's back to the arm's surface, along the optical axis


@pytest.mark.parametrize("self_filter", ["image", "radius"])
@pytest.mark.parametrize("link", [4, 5], ids=["upper_forearm", "lower_forearm"])
def test_a_ball_just_in_front_of_the_arm_is_kept(link, self_filter):
    r = robot()
    centre = link_points(EXTENDED, link).mean(0)
    eye = centre + np.array([1.4, -0.3, 0.5])  # in front of the robot, a little to the right and above
    cam = realsense_d435(320, 240, look_at(eye, centre))
    # the arm's surface on the optical axis (the centre pixel) from a noise-free render of the robot alone
    z_arm = float(render_depth_only(World(seed=0), r, EXTENDED, cam, noise=False)[cam.height // 2, cam.width // 2])
    assert 1.3 < z_arm < 1.6
    axis = (centre - eye) / np.linalg.norm(centre - eye)
    ball = Sphere(RADIUS, translation(eye + axis * (z_arm - GAP[self_filter] - RADIUS)))
    assert CollisionChecker(r, Scene((ball,))).is_valid(EXTENDED)  # the arm is free: the ball is not part of it
    depth = render_depth_only(World(seed=0, obstacles=(ball,)), r, EXTENDED, cam, np.random.default_rng(0),
                              noise=True)
    occ = perceive(depth, cam, r, EXTENDED, PerceptionSettings(self_filter=self_filter)).occupancy
    near = ball.signed_distance(occ.centers) < 0.03 if len(occ) else np.zeros(0, bool)
    # its visible cap fills 6-15 voxels of 3 cm; a filter that takes it for the robot leaves none
    assert near.sum() >= 3, f"{near.sum()} voxels within 3 cm of the ball (of {len(occ)})"
