"""trainer.render: simulated RealSense RGB-D by Embree ray casting (small cameras for speed).

The reference depths here come from the test's own pinhole model (:func:`_pinhole_rays`, written
from K and the pose alone) and trimesh's Embree intersector: nothing of the renderer's camera
code. The [train] extra (embreex) is always installed by ``make test``: without it these fail.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from service.camera import DEFAULT_CAMERA, look_at, realsense_d435
from service.robot import InvalidRobotState, load_robot
from service.scene import Box, translation
from trainer import render
from trainer.render import (
    LABEL_ARM,
    LABEL_NONE,
    LABEL_OBSTACLE,
    EmbreeMissing,
    Frame,
    RenderError,
    render_depth_only,
    render_rgbd,
)
from trainer.worlds import RIGHT_ARM_REST, World, random_world

SMALL = realsense_d435(160, 120, DEFAULT_CAMERA.pose)
REST = np.asarray(RIGHT_ARM_REST)


@pytest.fixture(scope="module")
def robot():
    return load_robot()


def _pinhole_rays(cam) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), unit directions (H*W, 3) in the base frame) of a pinhole camera, row-major pixels.

    Written here from the camera's K and optical-frame pose only: pixel (row i, column j) is the
    square [j, j+1) x [i, i+1) of image coordinates and its ray goes through its centre,
    K^-1 (j + 1/2, i + 1/2, 1); the optical frame has z forward, x right, y down.
    """
    j, i = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    pix = np.stack([j.ravel() + 0.5, i.ravel() + 0.5, np.ones(j.size)])  # (3, H*W) homogeneous pixel centres
    d = (np.linalg.inv(np.asarray(cam.k, float)) @ pix).T  # camera frame, z = 1
    d = d @ np.asarray(cam.pose, float)[:3, :3].T
    return np.asarray(cam.pose, float)[:3, 3], d / np.linalg.norm(d, axis=1, keepdims=True)


def _independent_depth(mesh: trimesh.Trimesh, cam) -> np.ndarray:
    """(H, W) z-depth (metres along the optical axis) of ``mesh`` alone, 0 where no ray hits it."""
    origin, dirs = _pinhole_rays(cam)
    loc, idx_ray, _ = trimesh.ray.ray_pyembree.RayMeshIntersector(mesh).intersects_location(
        np.broadcast_to(origin, dirs.shape), dirs, multiple_hits=False)
    ref = np.zeros(len(dirs))
    ref[idx_ray] = (loc - origin) @ np.asarray(cam.pose, float)[:3, 2]
    return ref.reshape(cam.height, cam.width)


@pytest.fixture(scope="module")
def box_scene():
    """A 1 x 0.2 x 1 m box whose front face (y = -1.6) is 1.4 m straight ahead of the camera."""
    world = World(seed=0, obstacles=(Box(size=(1.0, 0.2, 1.0), pose=translation([3.0, -1.5, 0.3]), name="box"),))
    cam = realsense_d435(160, 120, look_at(np.array([3.0, -3.0, 0.3]), np.array([3.0, 0.0, 0.3])))
    return world, cam


def test_shapes_and_dtypes(robot):
    w = World(seed=0)
    f = render_rgbd(w, robot, REST, SMALL, np.random.default_rng(0))
    assert isinstance(f, Frame) and f.camera is SMALL
    assert f.rgb.shape == (120, 160, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (120, 160) and f.depth.dtype == np.float32
    assert f.labels.shape == (120, 160) and f.labels.dtype == np.uint8
    np.testing.assert_array_equal(f.q_start, REST)
    assert np.all(f.depth >= 0) and np.all(f.depth <= 6.0)


def test_box_depth_is_z_along_the_optical_axis(robot, box_scene):
    world, cam = box_scene
    f = render_rgbd(world, robot, REST, cam, noise=False)
    on_box = f.labels == LABEL_OBSTACLE
    assert on_box[40:80, 60:100].all()  # the box fills the image centre
    # every pixel on the flat face has the same z (a ray length would grow off-axis)
    np.testing.assert_allclose(f.depth[on_box], 1.4, atol=1e-4)
    # the face, projected by hand: camera x = world x - 3, camera y = -(world z - 0.3), z = 1.4 m, so its
    # corners (x in [2.5, 3.5], z in [-0.2, 0.8]) land at u = cx +- fx * 0.5 / 1.4, v = cy +- fy * 0.5 / 1.4
    fx, fy, cx, cy = cam.k[0, 0], cam.k[1, 1], cam.k[0, 2], cam.k[1, 2]
    u0, u1, v0, v1 = cx - fx * 0.5 / 1.4, cx + fx * 0.5 / 1.4, cy - fy * 0.5 / 1.4, cy + fy * 0.5 / 1.4
    uc, vc = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)  # pixel centres
    inside = (uc > u0 + 0.5) & (uc < u1 - 0.5) & (vc > v0 + 0.5) & (vc < v1 - 0.5)
    outside = (uc < u0 - 0.5) | (uc > u1 + 0.5) | (vc < v0 - 0.5) | (vc > v1 + 0.5)
    assert inside.sum() > 5000 and outside.sum() > 2000
    assert on_box[inside].all() and not on_box[outside].any()
    # with noise: sigma ~ 2 cm * (1.4 / 3)^2 = 4.4 mm, 1 % dropouts
    noisy = render_rgbd(world, robot, REST, cam, np.random.default_rng(0)).depth[on_box]
    read = noisy[noisy > 0]
    assert abs(np.median(read) - 1.4) < 0.002
    assert 0.6 * 0.0044 < read.std() < 1.5 * 0.0044
    assert 0.002 < np.mean(noisy == 0) < 0.03


def test_robot_appears_where_its_mesh_is(robot):
    w = World(seed=0)
    q = np.zeros(7)
    f = render_rgbd(w, robot, q, SMALL, noise=False)
    mask = f.robot_mask
    assert mask.sum() > 500 and (f.labels == LABEL_ARM).sum() > 100
    # Independent ray cast of robot.meshes_at(q) alone: the test's pinhole rays, trimesh's own intersector.
    ref = _independent_depth(robot.meshes_at(q), SMALL)
    np.testing.assert_allclose(f.depth[mask], ref[mask], atol=2e-3)
    assert np.mean(ref[mask] > 0) == 1.0
    # robot colours: the arm's red covers are redder than they are green
    arm_rgb = f.rgb[f.labels == LABEL_ARM].astype(float)
    assert arm_rgb[:, 0].mean() > 1.3 * arm_rgb[:, 1].mean()
    # moving the arm moves its pixels
    g = render_rgbd(w, robot, REST, SMALL, noise=False)
    assert np.any((g.labels == LABEL_ARM) != (f.labels == LABEL_ARM))


def test_human_is_seen(robot):
    w = random_world(3, robot=robot)
    f = render_rgbd(w, robot, REST, SMALL, noise=False)
    assert (f.labels == LABEL_OBSTACLE).sum() > 300


def test_deterministic_and_noise_free(robot):
    w = random_world(5, robot=robot)
    a = render_rgbd(w, robot, REST, SMALL, noise=False)
    b = render_rgbd(w, robot, REST, SMALL, noise=False)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, b.depth)
    # no dropouts without noise: every ray that hits something within range has a reading
    assert np.all((a.depth > 0) == (a.labels != LABEL_NONE))
    np.testing.assert_array_equal(render_depth_only(w, robot, REST, SMALL), a.depth)
    n1 = render_rgbd(w, robot, REST, SMALL, np.random.default_rng(7))
    n2 = render_rgbd(w, robot, REST, SMALL, np.random.default_rng(7))
    n3 = render_rgbd(w, robot, REST, SMALL, np.random.default_rng(8))
    np.testing.assert_array_equal(n1.depth, n2.depth)
    np.testing.assert_array_equal(n1.rgb, n2.rgb)
    assert not np.array_equal(n1.depth, n3.depth)


def test_bad_inputs(robot):
    w = World(seed=0)
    with pytest.raises(InvalidRobotState):
        render_rgbd(w, robot, np.zeros(6), SMALL)
    with pytest.raises(RenderError):
        render_rgbd("world", robot, REST, SMALL)
    with pytest.raises(RenderError):
        render_rgbd(w, robot, REST, "camera")
    with pytest.raises(RenderError):
        render_rgbd(w, robot, REST, SMALL, rng=3)


def test_missing_embree_is_a_clear_error(robot, monkeypatch):
    monkeypatch.setattr(render, "_rtcs", None)
    with pytest.raises(EmbreeMissing, match="embreex"):
        render_depth_only(World(seed=0), robot, REST, SMALL)


# ----------------------------------------------------------------------------- the whole robot, camera mounts


def test_whole_robot_is_drawn_at_its_full_state(robot):
    """Left arm, head pan and fingers at the given state: the depth of robot pixels is a ray cast of
    trimesh.util.concatenate(robot.body_meshes_at(state)) alone; moving the left arm moves its pixels."""
    from service.robot import RobotState

    w = World(seed=0)
    cam = realsense_d435(200, 150, look_at(np.array([2.2, 0.6, 1.0]), np.array([0.2, 0.1, 0.1])))  # sees the left arm
    state = RobotState(arm=REST, left=np.array([0.5, -0.3, 0.0, 1.0, 0.0, 0.5, 0.0]), head_pan=0.8,
                       right_gripper=0.02, left_gripper=0.0)
    f = render_rgbd(w, robot, state, cam, noise=False)
    assert f.state.same_fixed_joints(state) and np.array_equal(f.q_start, REST)
    ref = _independent_depth(trimesh.util.concatenate(list(robot.body_meshes_at(state).values())), cam)
    mask = f.robot_mask
    assert mask.sum() > 1500
    np.testing.assert_allclose(f.depth[mask], ref[mask], atol=2e-3)
    assert np.mean(ref[mask] > 0) == 1.0 and np.mean(mask[ref > 0]) > 0.99
    moved = render_rgbd(w, robot, RobotState(arm=REST, head_pan=0.8, right_gripper=0.02, left_gripper=0.0), cam,
                        noise=False)
    assert np.sum(moved.robot_mask != mask) > 200
    # a plain (7,) start still renders, with RobotState's defaults for the rest
    default = render_rgbd(w, robot, REST, cam, noise=False)
    assert default.state is not None and default.state.right_gripper is None


def test_random_mounts(robot):
    from trainer.render import MOUNTS, WORKSPACE_TARGET, random_mount

    rng = np.random.default_rng(0)
    draws = [random_mount(rng, 160, 120) for _ in range(600)]
    kinds = [k for k, _ in draws]
    share = {k: kinds.count(k) / len(kinds) for k in MOUNTS}
    assert abs(share["training"] - 0.5) < 0.07 and abs(share["jittered"] - 1 / 6) < 0.05
    assert abs(share["other"] - 1 / 3) < 0.06
    for kind, cam in draws:
        assert (cam.width, cam.height) == (160, 120)
        if kind == "training":
            np.testing.assert_array_equal(cam.pose, DEFAULT_CAMERA.pose)
            continue
        assert cam.pose[0, 3] >= -1.3  # in front of the back wall
        p = np.linalg.inv(cam.pose) @ np.append(WORKSPACE_TARGET, 1.0)  # the workspace is in view
        u, v = cam.k[0, 0] * p[0] / p[2] + cam.k[0, 2], cam.k[1, 1] * p[1] / p[2] + cam.k[1, 2]
        assert p[2] > 0.5 and 0 <= u < 160 and 0 <= v < 120
    others = np.array([cam.pose[:3, 3] for k, cam in draws if k == "other"])
    assert np.ptp(others[:, 1]) > 3.0 and np.ptp(others[:, 2]) > 1.5  # spread round the workspace
    with pytest.raises(RenderError):
        random_mount(3)
