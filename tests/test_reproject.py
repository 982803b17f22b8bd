"""service.reproject and encoding.encode_frame: every camera mount yields the canonical (training) view."""

from __future__ import annotations

import time

import numpy as np
import pytest

from service import encoding
from service.camera import DEFAULT_CAMERA, DEFAULT_DEPTH_RANGE, Camera, look_at, realsense_d435
from service.reproject import ReprojectError, reproject, scaled_intrinsics

LIM = np.tile([[-3.0, 3.0]], (7, 1))
Q0 = np.zeros(7)
D_SPAN = DEFAULT_DEPTH_RANGE[1] - DEFAULT_DEPTH_RANGE[0]


def _pose(eye, rot=np.eye(3)) -> np.ndarray:
    p = np.eye(4)
    p[:3, :3] = rot
    p[:3, 3] = eye
    return p


def _plane_frame(camera: Camera, z: float) -> tuple[np.ndarray, np.ndarray]:
    """A fronto-parallel wall z metres in front of ``camera``: (rgb, depth)."""
    rgb = np.zeros((camera.height, camera.width, 3), np.uint8)
    rgb[..., 0] = np.arange(camera.width)[None, :] % 256
    rgb[..., 1] = 200
    return rgb, np.full((camera.height, camera.width), z, np.float32)


# ----------------------------------------------------------------------------- analytic scenes


def test_wall_seen_from_farther_back_is_at_the_right_depth_with_holes_outside_the_view():
    src = realsense_d435(640, 480, _pose([0.0, 0.0, 0.0]))
    dst = realsense_d435(640, 480, _pose([0.0, 0.0, -0.5]))  # 0.5 m behind, same axis
    rgb, depth = _plane_frame(src, 3.0)
    out_rgb, out_z = reproject(rgb, depth, src, dst, 64, 64)
    filled = out_z > 0
    np.testing.assert_allclose(out_z[filled], 3.5, atol=1e-4)
    assert np.all(out_rgb[filled, 1] == 200) and np.all(out_rgb[~filled] == 0)
    # the source's view covers 3/3.5 of the target's width and height, centred; the rest is a hole
    assert abs(filled.mean() - (3.0 / 3.5) ** 2) < 0.04
    assert not filled[0].any() and not filled[:, 0].any() and filled[32, 32]


def test_nearest_point_wins_and_far_points_do_not_shine_through():
    cam = realsense_d435(640, 480, _pose([0.0, 0.0, 0.0]))
    rgb, depth = _plane_frame(cam, 4.0)
    depth[200:280, 280:360] = 2.0  # a plate in front of the wall
    rgb[200:280, 280:360] = (255, 0, 0)
    other = realsense_d435(640, 480, _pose([0.3, 0.0, 0.0]))  # 0.3 m to the right, same orientation
    out_rgb, out_z = reproject(rgb, depth, cam, other, 64, 64, carve_unseen=False)
    plate = (out_z > 0) & (out_z < 3.0)
    assert plate.sum() >= 40
    np.testing.assert_allclose(out_z[plate], 2.0, atol=1e-4)
    assert np.all(out_rgb[plate] == (255, 0, 0))
    np.testing.assert_allclose(out_z[(out_z > 0) & ~plate], 4.0, atol=1e-4)


def test_space_the_source_did_not_see_becomes_a_hole():
    """A plate 2 m away in front of a wall 4 m away; a target off to the side and turned looks past the
    plate's edge. Its rays through the plate's 'object depth' (0.05-0.3 m behind it, hidden from the source)
    would show the wall behind it; they give holes instead. Rays that stay clear of the plate keep the wall."""
    cam = realsense_d435(640, 480, _pose([0.0, 0.0, 0.0]))
    rgb, depth = _plane_frame(cam, 4.0)
    k = cam.k
    u = (np.arange(640) + 0.5 - k[0, 2]) / k[0, 0] * 2.0
    v = (np.arange(480) + 0.5 - k[1, 2]) / k[1, 1] * 2.0
    depth[(np.abs(u)[None, :] < 0.4) & (np.abs(v)[:, None] < 0.4)] = 2.0
    target = realsense_d435(640, 480, look_at(np.array([1.5, 0.0, 0.5]), np.array([-0.3, 0.0, 3.0]),
                                              up=np.array([0.0, -1.0, 0.0])))
    _, seen = reproject(rgb, depth, cam, target, 64, 64, carve_unseen=False)
    _, carved = reproject(rgb, depth, cam, target, 64, 64, carve_unseen=True)
    # march every target cell's ray: does it cross the slab hidden behind the plate, or come near the plate?
    kt = scaled_intrinsics(target, 64, 64)
    a = (np.arange(64) + 0.5 - kt[0, 2]) / kt[0, 0]
    b = (np.arange(64) + 0.5 - kt[1, 2]) / kt[1, 1]
    d = np.stack(np.broadcast_arrays(a[None, :], b[:, None], np.ones((64, 64))), -1) @ target.pose[:3, :3].T
    through = np.zeros((64, 64), bool)
    near = np.zeros((64, 64), bool)
    for t in np.linspace(0.1, 6.0, 600):
        p = target.pose[:3, 3] + t * d
        inside = (np.abs(p[..., 0]) < 0.38) & (np.abs(p[..., 1]) < 0.38)
        through |= inside & (p[..., 2] > 2.05) & (p[..., 2] < 2.3)
        near |= (np.abs(p[..., 0]) < 0.5) & (np.abs(p[..., 1]) < 0.5) & (p[..., 2] > 1.9) & (p[..., 2] < 2.45)
    wall_through = through & (seen > 2.5)
    assert wall_through.sum() >= 20  # without the rule, the wall hidden behind the plate shows through
    assert not (carved[wall_through] > 0).any()
    keep = ~near & (seen > 0)
    assert keep.sum() > 1000
    np.testing.assert_array_equal(carved[keep], seen[keep])


def test_same_pose_other_resolution_is_a_plain_resample():
    cam = realsense_d435(320, 240, DEFAULT_CAMERA.pose)
    rgb, depth = _plane_frame(cam, 3.0)
    depth[::7, ::5] = 0.0  # dropouts
    _, z = reproject(rgb, depth, cam, DEFAULT_CAMERA, 32, 32)
    np.testing.assert_allclose(z, 3.0, atol=1e-4)  # every cell filled (each has several samples)


def test_bad_input_raises():
    cam = realsense_d435(64, 48, _pose([0.0, 0.0, 0.0]))
    rgb, depth = _plane_frame(cam, 2.0)
    with pytest.raises(ReprojectError):
        reproject(rgb[..., :2], depth, cam, cam, 32, 32)
    with pytest.raises(ReprojectError):
        reproject(rgb, depth[:-1], cam, cam, 32, 32)
    with pytest.raises(ReprojectError):
        reproject(rgb, depth, DEFAULT_CAMERA, cam, 32, 32)  # frame size is not the camera's
    with pytest.raises(ReprojectError):
        reproject(rgb, depth, cam, "canonical", 32, 32)
    with pytest.raises(ReprojectError):
        reproject(rgb, depth, cam, cam, 0, 32)
    with pytest.raises(encoding.EncodingError):
        encoding.encode_frame(rgb, depth[:-1], cam, DEFAULT_CAMERA, Q0, Q0, LIM, DEFAULT_DEPTH_RANGE)
    with pytest.raises(encoding.EncodingError):
        encoding.encode_frame(rgb, depth, DEFAULT_CAMERA, DEFAULT_CAMERA, Q0, Q0, LIM, DEFAULT_DEPTH_RANGE)


def test_cost_640x480_is_a_few_ms():
    cam = realsense_d435(640, 480, look_at(np.array([0.7, -2.8, 1.2]), np.array([0.55, -0.45, 0.05])))
    rgb, depth = _plane_frame(cam, 2.5)
    encoding.encode_frame(rgb, depth, cam, DEFAULT_CAMERA, Q0, Q0, LIM, DEFAULT_DEPTH_RANGE)  # compile / load
    t = time.perf_counter()
    for _ in range(10):
        encoding.encode_frame(rgb, depth, cam, DEFAULT_CAMERA, Q0, Q0, LIM, DEFAULT_DEPTH_RANGE)
    per_call = (time.perf_counter() - t) / 10
    assert per_call < 0.02, f"{per_call * 1e3:.1f} ms"  # ~1-2 ms measured; generous for a shared machine


def test_encode_frame_without_canonical_camera_is_the_paper_encoding():
    cam = realsense_d435(640, 480, DEFAULT_CAMERA.pose)
    rgb, depth = _plane_frame(cam, 2.0)
    a = encoding.encode_frame(rgb, depth, cam, None, Q0, Q0, LIM, DEFAULT_DEPTH_RANGE)
    np.testing.assert_array_equal(a, encoding.encode_rgbd(rgb, depth, Q0, Q0, LIM, DEFAULT_DEPTH_RANGE))


# ----------------------------------------------------------------------------- rendered scenes


@pytest.fixture(scope="module")
def scene():
    pytest.importorskip("embreex")
    from service.robot import RobotState, load_robot
    from trainer.render import render_rgbd
    from trainer.worlds import RIGHT_ARM_REST, random_world

    robot = load_robot()
    world = random_world(3, robot=robot, table_probability=1.0)
    state = RobotState(arm=np.asarray(RIGHT_ARM_REST), head_pan=0.3, right_gripper=0.01, left_gripper=0.02)

    def frame(camera):
        return render_rgbd(world, robot, state, camera, noise=False)

    return frame


def test_training_camera_frame_reprojects_to_itself(scene):
    f = scene(DEFAULT_CAMERA)
    _, z = reproject(f.rgb, f.depth, DEFAULT_CAMERA, DEFAULT_CAMERA, 64, 64)
    # the same camera rendered directly at 64 x 64 (pixel centres): the reference
    small = Camera(64, 64, scaled_intrinsics(DEFAULT_CAMERA, 64, 64), DEFAULT_CAMERA.pose)
    ref = scene(small).depth
    both = (z > 0) & (ref > 0)
    assert both.sum() >= 0.99 * (ref > 0).sum()
    err = np.abs(z[both] - ref[both])
    # each cell keeps its nearest strided sample, not the cell centre's: ~1 cm on slanted floor and wall
    assert np.median(err) < 0.02 and np.mean(err < 0.05) > 0.9, (np.median(err), np.mean(err < 0.05))
    # and the encoded image is the paper's direct encoding up to edge cells
    y_direct = encoding.encode_rgbd(f.rgb, f.depth, Q0, Q0, LIM, DEFAULT_DEPTH_RANGE)
    y = encoding.encode_frame(f.rgb, f.depth, DEFAULT_CAMERA, DEFAULT_CAMERA, Q0, Q0, LIM, DEFAULT_DEPTH_RANGE)
    assert np.all((y[3] > 0) == (y_direct[3] > 0))
    d_err = np.abs(y[3] - y_direct[3]) * D_SPAN  # metres
    assert np.median(d_err) < 0.02 and d_err.mean() < 0.08, (np.median(d_err), d_err.mean())  # ~1.2, ~4.7 cm
    assert np.abs(y[:3] - y_direct[:3]).mean() < 0.02
    np.testing.assert_array_equal(y[4], y_direct[4])


MOUNTS = {  # eye, target (base frame): as benchmarks.hard_worlds' jittered, side and above mounts
    "jittered": ([3.35, -0.55, 1.5], [0.65, -0.45, 0.1]),
    "side": ([0.7, -2.8, 1.2], [0.55, -0.45, 0.05]),
    "above": ([1.6, -0.55, 2.3], [0.55, -0.45, -0.15]),
}
# measured (world 3 with a table, robot at a full state): mean abs depth error on cells both see,
# metres: jittered ~0.03, side ~0.15, above ~0.15 (edges and surfaces one camera sees obliquely);
# medians 0.5-1.5 cm
MAX_MEAN_ERROR = {"jittered": 0.06, "side": 0.25, "above": 0.25}
MIN_COMMON = {"jittered": 0.85, "side": 0.25, "above": 0.35}


@pytest.mark.parametrize("mount", sorted(MOUNTS))
def test_another_mount_reprojects_close_to_the_training_view(scene, mount):
    f0 = scene(DEFAULT_CAMERA)
    ref = encoding.encode_frame(f0.rgb, f0.depth, DEFAULT_CAMERA, DEFAULT_CAMERA, Q0, Q0, LIM, DEFAULT_DEPTH_RANGE)
    eye, target = MOUNTS[mount]
    cam = realsense_d435(640, 480, look_at(np.array(eye), np.array(target)))
    f = scene(cam)
    y = encoding.encode_frame(f.rgb, f.depth, cam, DEFAULT_CAMERA, Q0, Q0, LIM, DEFAULT_DEPTH_RANGE)
    both = (ref[3] > 0) & (y[3] > 0)
    assert both.mean() >= MIN_COMMON[mount]
    err = np.abs(ref[3] - y[3])[both] * D_SPAN
    assert np.median(err) < 0.03, np.median(err)
    assert err.mean() < MAX_MEAN_ERROR[mount], err.mean()
    # holes elsewhere: all four image channels 0, and nothing appears where the training camera saw nothing
    holes = y[3] == 0
    assert np.all(y[:3, holes] == 0)
    assert np.all(ref[3][y[3] > 0] > 0)
    if mount != "jittered":
        assert holes.mean() > 0.2  # a side or top view does not see all of the training view
    # the unrelated frame (the raw image, not re-projected) is much farther from the training view
    raw = encoding.encode_rgbd(f.rgb, f.depth, Q0, Q0, LIM, DEFAULT_DEPTH_RANGE)
    raw_both = (ref[3] > 0) & (raw[3] > 0)
    assert (np.abs(ref[3] - raw[3])[raw_both] * D_SPAN).mean() > err.mean()


# ----------------------------------------------------------------------------- the service uses it


def test_pipeline_encodes_through_encode_frame_with_the_requests_and_the_cards_camera(model_path, monkeypatch):
    from ganplan_client import models as wire

    from service.inference import Generator
    from service.pipeline import Pipeline
    from service.robot import load_robot
    from tests.conftest import GOAL, START

    robot = load_robot()
    gen = Generator(model_path, joint_names=robot.joint_names, joint_limits=robot.joint_limits)
    pipe = Pipeline(robot=robot, generator=gen, card=gen.card)
    seen = {}
    real = encoding.encode_frame

    def spy(rgb, depth, camera, canonical, *rest):
        seen.update(camera=camera, canonical=canonical)
        return real(rgb, depth, camera, canonical, *rest)

    monkeypatch.setattr(encoding, "encode_frame", spy)
    cam = realsense_d435(640, 480, look_at(np.array(MOUNTS["side"][0]), np.array(MOUNTS["side"][1])))
    request = wire.PlanRequest.model_validate({
        "start_state": {"position": list(START)}, "goal_state": {"position": list(GOAL)},
        "rgb": {"encoding": "png", "data": "AA=="}, "depth": {"encoding": "png16_mm", "data": "AA=="},
        "camera": cam.to_dict(), "planner": "rrtconnect", "sampler": "learned", "allowed_planning_time": 1.0,
        "seed": 1})
    rgb = np.full((480, 640, 3), 90, np.uint8)
    depth = np.full((480, 640), 4000, np.uint16)
    pipe.plan(request, rgb, depth)
    np.testing.assert_allclose(seen["camera"].pose, cam.pose, atol=1e-9)
    np.testing.assert_allclose(seen["canonical"].pose, Camera.from_dict(gen.card.camera).pose, atol=1e-9)


def test_warm_up_compiles_both_kernels():
    import subprocess
    import sys

    code = ("from service import reproject as R; assert not R._splat.signatures; R.warm_up(); "
            "print(len(R._splat.signatures), len(R._carve_unseen.signatures))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["1", "1"]
