# The installed camera: the calibration of the one camera this cell's frames come from.
# Mounted at /etc/ganplan/camera.json and read through GANPLAN_CAMERA (deployment.yaml).
# Every plan request without its own `camera` is perceived from this camera; /v1/model shows
# it as `installed_camera`. A bad value (non-unit quaternion, k not 9 numbers, fx/fy <= 0,
# size not matching the frames) stops the pod at start-up, so a wrong calibration is loud.
#
# EXAMPLE VALUES: these are the training camera's (the shipped model's camera, 3.6 m in front
# of the right arm). Replace them with your calibration:
#   width, height  image size in pixels; frames of another size are refused (422), K is not rescaled
#   k              intrinsics, row-major 3x3: [fx, 0, cx, 0, fy, cy, 0, 0, 1] in pixels
#   pose           optical frame (z forward, x right, y down) in Baxter's base frame:
#                  position [x, y, z] metres, orientation [qx, qy, qz, qw] (unit quaternion)
# Pods read it at start-up: after changing it, `kubectl rollout restart deployment/ganplan`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: ganplan-camera
  labels: { app.kubernetes.io/name: ganplan, app.kubernetes.io/component: planner }
data:
  camera.json: |
    {
      "width": 640,
      "height": 480,
      "k": [465.60288917518244, 0.0, 320.0,
            0.0, 625.2213755265124, 240.0,
            0.0, 0.0, 1.0],
      "pose": {
        "position": [3.5, -0.7, 1.35],
        "orientation": [0.6075839947796567, 0.5671248447319709, -0.37943163373663097, -0.40650059667272703]
      }
    }
