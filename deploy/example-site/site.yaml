# An example site: the analytic crossroads of twin/synthetic.py seen by two cameras.
# Every key is checked; see common/site.py for each field's meaning, default and bounds.
site: crossroads
paths: paths.json
cameras:
  - id: cam1
    source: cam1.mp4
    image_size: [1280, 720]
    intrinsics: {fx: 900.0, fy: 900.0, cx: 640.0, cy: 360.0}
    pose: {position: [-25.0, -25.0, 12.0], yaw_deg: 45.0, pitch_deg: 25.0, roll_deg: 0.0}
  - id: cam2
    source: cam2.mp4
    image_size: [1280, 720]
    intrinsics: {fx: 900.0, fy: 900.0, cx: 640.0, cy: 360.0}
    pose: {position: [25.0, 25.0, 12.0], yaw_deg: -135.0, pitch_deg: 25.0}
zones:
  - id: junction
    polygon: [[-12, -12], [12, -12], [12, 12], [-12, 12]]
thresholds:
  d_path: 2.5
  d: 1.5
  dt: 0.3
  horizon_s: 3.0
  n_future: 30
  alarm_p: 0.85
