"""``ganplan-train render-problem FILE.json --out DIR``: a scene problem file -> an RGB-D frame of it.

``ganplan plan`` checks a scene file's primitives as given; its learned sampler
also needs an image for the generator. This renders the scene with the
simulated RealSense (service's robot at the file's full start state, sensor
noise drawn from ``--seed``) and writes, in DIR:

* ``frame.npz``: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres
  (0 = no reading), ``camera`` (the camera JSON, as on the wire);
* ``problem.json``: the file with ``"frame": "frame.npz"`` added: collisions
  against the scene, the frame for the generator;
* ``frame_problem.json``: the same without the scene: what ``POST /v1/plan``
  would see (perception turns the depth image into the obstacles).

The camera: ``--camera`` (a JSON file or inline JSON), else the file's
``camera``, else the training camera (``service.camera.DEFAULT_CAMERA``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from service.camera import DEFAULT_CAMERA, Camera, load_camera_setting
from service.problem_file import load_problem
from service.robot import load_robot

from .render import RenderError, render_rgbd
from .worlds import World


def render_problem(path: str | Path, out: str | Path, camera: str | None = None, seed: int = 0,
                   noise: bool = True) -> dict[str, Path]:
    """Render the scene of problem file ``path`` into ``out`` -> {"frame", "problem", "frame_problem"} paths.

    Raises service.problem_file.ProblemError (unusable file), RenderError (no scene, no embree),
    service.camera.CameraError (bad ``camera``).
    """
    path, out = Path(path), Path(out)
    robot = load_robot()
    problem = load_problem(path, robot)
    if problem.scene is None:
        raise RenderError(f"{path} has no 'scene' to render (it is a frame file already)")
    if problem.rgb is not None:
        raise RenderError(f"{path} already has a 'frame'")
    if camera is not None:
        cam = Camera.from_dict(load_camera_setting(camera)[0])
    elif problem.camera is not None:
        cam = Camera.from_dict(problem.camera)
    else:
        cam = DEFAULT_CAMERA
    frame = render_rgbd(World(seed=seed, obstacles=problem.scene.obstacles), robot, problem.state, cam,
                        np.random.default_rng(seed), noise=noise)
    out.mkdir(parents=True, exist_ok=True)
    files = {"frame": out / "frame.npz", "problem": out / "problem.json", "frame_problem": out / "frame_problem.json"}
    np.savez_compressed(files["frame"], rgb=frame.rgb, depth=frame.depth.astype(np.float32),
                        camera=np.array(json.dumps(cam.to_dict())))
    doc = json.loads(path.read_text(encoding="utf-8"))
    doc.pop("camera", None)  # the frame's .npz holds the camera it was rendered with
    note = f"rendered from {path.name} by ganplan-train render-problem (seed {seed})"
    doc["description"] = f"{doc['description']} ({note})" if doc.get("description") else note
    files["problem"].write_text(json.dumps({**doc, "frame": files["frame"].name}, indent=2) + "\n")
    frame_only = {k: v for k, v in doc.items() if k not in ("scene", "floor_z")}
    files["frame_problem"].write_text(json.dumps({**frame_only, "frame": files["frame"].name}, indent=2) + "\n")
    return files
