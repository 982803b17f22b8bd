"""trainer.dataset: one world's shard with full robot states, random mounts and re-projected frames."""

from __future__ import annotations

import json

import embreex  # noqa: F401  (the [train] extra, which `make test` always installs: without it this fails)
import numpy as np
import pytest
import sklearn  # noqa: F401


@pytest.fixture(scope="module")
def shard(tmp_path_factory):
    from trainer.dataset import DatasetConfig, build_world_shard

    out = tmp_path_factory.mktemp("ds")
    cfg = DatasetConfig(worlds=1, pairs_per_world=4, seed=3, rrtstar_time=0.3, pairs_per_state=2, workers=1,
                        render_width=160, render_height=120)
    summary = build_world_shard(cfg, 0, str(out))
    with np.load(out / "shard-00000.npz") as z:
        data = {k: z[k] for k in z.files}
    return cfg, out, summary, data


def test_shard_holds_full_states_and_cameras(shard):
    from service import encoding
    from trainer.render import MOUNTS

    cfg, out, summary, data = shard
    n = summary["pairs"]
    assert n >= 2 and summary["failed"] == 4 - n
    assert data["y0"].shape == (n, 5, 32, 32) and data["y0"].min() >= 0 and data["y0"].max() <= 1
    assert data["left"].shape == (n, 7) and data["head_pan"].shape == (n,) and data["grippers"].shape == (n, 2)
    assert data["camera_pose"].shape == (n, 4, 4) and set(data["camera_kind"]) <= set(range(len(MOUNTS)))
    assert set(np.unique(data["state_group"])) <= {0, 1}  # world 0: groups 0 * 1000 + 0, 1
    for i in range(n):
        r = data["camera_pose"][i][:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
        start, goal = data["start"][i], data["goal"][i]
        np.testing.assert_allclose(encoding.read_condition(data["y0"][i], np.array(
            [[-1.70168, 1.70168], [-2.147, 1.047], [-3.0541, 3.0541], [-0.05, 2.618], [-3.059, 3.059],
             [-1.5707, 2.094], [-3.059, 3.059]]))[0], start, atol=0.05)


def test_ground_truth_is_free_at_the_samples_full_state(shard):
    from service.collision import CollisionChecker
    from service.robot import load_robot
    from trainer.dataset import ground_truth_paths, load_world, sample_state

    cfg, out, summary, data = shard
    robot = load_robot()
    world = load_world(out, 0)
    for i in range(summary["pairs"]):
        state = sample_state(data, i)
        assert state.right_gripper is not None and state.left_gripper is not None
        checker = CollisionChecker(robot, world.to_scene(), state=state)
        path = ground_truth_paths(data, i)
        np.testing.assert_allclose(path[0], data["start"][i])
        np.testing.assert_allclose(path[-1], data["goal"][i])
        assert checker.path_valid(path, 0.01)


def test_frames_are_reprojected_into_the_canonical_camera(shard):
    """Re-rendering a sample's frame (noise-free) from its camera and encoding it with encode_frame gives
    (nearly) the stored y0: the dataset uses the same function as the service."""
    from service import encoding
    from service.camera import DEFAULT_DEPTH_RANGE, Camera, realsense_d435
    from service.robot import load_robot
    from trainer.dataset import load_world, sample_state
    from trainer.render import render_rgbd

    cfg, out, summary, data = shard
    robot = load_robot()
    world = load_world(out, 0)
    for i in range(summary["pairs"]):
        cam = realsense_d435(cfg.render_width, cfg.render_height, data["camera_pose"][i])
        f = render_rgbd(world, robot, sample_state(data, i), cam, noise=False)
        y = encoding.encode_frame(f.rgb, f.depth, cam, cfg.canonical_camera, data["start"][i], data["goal"][i],
                                  robot.joint_limits, DEFAULT_DEPTH_RANGE)
        both = (y[3] > 0) & (data["y0"][i][3] > 0)
        assert both.sum() > 0.8 * (y[3] > 0).sum()
        assert np.median(np.abs(y[3] - data["y0"][i][3])[both]) < 0.01  # sensor noise only
    manifest_camera = json.loads(json.dumps(cfg.canonical_camera.to_dict()))
    assert np.allclose(Camera.from_dict(manifest_camera).pose, cfg.canonical_camera.pose)
