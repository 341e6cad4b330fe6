# Simulator configuration of the bundled sample (the effective SimConfig of scenario "sample").
# Made by: gvio simulate --scenario sample --seed 1 --config sample_data/sample.yaml --out sample_data/sample.mcap
enu_origin_lat_deg: 49.0069
enu_origin_lon_deg: 8.4037
enu_origin_alt_m: 115.0
start_time_ns: 1700000000000000000
gravity_mps2: 9.80665
vehicle:
  v_cruise_mps: 13.0
  speed_variation: 0.2
  a_accel_mps2: 1.5
  a_brake_mps2: 2.5
  a_lat_max_mps2: 2.5
  v_max_mps: 14.5
  stationary_start_s: 4.0
  stationary_end_s: 3.0
  speed_smoothing_s: 1.0
  turn_length_m: 30.0
  imu_height_m: 0.5
  roll_per_lat_accel_rad: 0.008
  road_undulation_m: 0.25
camera:
  width_px: 800
  height_px: 600
  hfov_deg: 90.0
  rate_hz: 20.0
  p_body_camera_m:
  - 0.4
  - 0.0
  - 1.0
  pitch_down_deg: 0.0
  jpeg_quality: 60
  colour: false
  blackout_level: 3
  blackout_noise: 1.5
  image_noise_sigma: 0.0
imu:
  rate_hz: 100.0
  gyro_noise_sigma_radps: 0.001
  accel_noise_sigma_mps2: 0.01
  gyro_random_walk_radps2_rthz: 1.0e-05
  accel_random_walk_mps3_rthz: 0.0001
  gyro_bias_init_sigma_radps: 0.002
  accel_bias_init_sigma_mps2: 0.03
gnss:
  rate_hz: 10.0
  sigma_enu_m:
  - 1.0
  - 1.0
  - 1.0
  noise_correlation_s: 0.0
  p_body_gnss_m:
  - 0.3
  - 0.0
  - 1.2
  lever_arm_error_m:
  - 0.0
  - 0.0
  - 0.0
  latency_s: 0.0
  latency_drift_s_per_s: 0.0
  latency_sin_amplitude_s: 0.0
  latency_sin_period_s: 600.0
odom:
  rate_hz: 20.0
  position_noise_m_per_rtm: 0.02
  yaw_noise_rad_per_rtm: 0.0018
  yaw_noise_rad_per_rad: 0.004
  scale_error_sigma: 0.01
  roll_pitch_sigma_rad: 0.002
  floor_position_sigma_m: 0.001
  floor_yaw_sigma_rad: 0.0001
