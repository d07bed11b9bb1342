gait:
  preset: null
  amp_pitch_deg: 39.999996
  amp_yaw_deg: 19.999998
  freq: 0.39975
  phase_step_deg: 30.0
  phase0_deg: 0.0
  signs:
  - 1.0
  - 1.0
  - -1.0
  - -1.0
  - 1.0
  - 1.0
  - -1.0
  - -1.0
  - 1.0
  - 1.0
  - -1.0
  offsets_deg:
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  t_settle: 0.25
  t_ramp: 0.25
