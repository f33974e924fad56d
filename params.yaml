# croptrail parameters: one section per stage; `croptrail <stage> --params FILE` picks another file,
# command-line flags override these values. DVC tracks the same keys (dvc.yaml `params:`).

simulate:
  # The built-in default data set: per preset, 4 recordings of 12 s at 640x480 and 15 fps (~720 frames),
  # sized so that the default pipeline stays within ~30 minutes on a 2-core machine.
  format: ros1            # ros1 | mcap | sqlite3
  recordings: 4
  duration: 12.0          # seconds per recording
  width: 640
  height: 480
  fps: 15.0               # RealSense D435i colour rate used for SB20/BUP20
  seed: 0
  label_every: 10         # sparse annotation: every 10th frame carries labels
  drop_probability: 0.0
  stamp_jitter_ms: 1.5

extract:
  stamps: header          # header | receive
  odom_gap_s: 0.25        # frames inside a longer odometry gap are dropped, never interpolated
  base_frame: base_link
