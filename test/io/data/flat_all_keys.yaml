# kls_fusion parameters in the flat layout of earlier versions: every key, each set off its default
# (test/io/test_config_legacy.py checks that each value lands at its new place).
kls_fusion:
  ros__parameters:
    topics:
      imu: /flat/imu
      gnss: /flat/gnss
      frame_angle: /flat/frame_angle
      points: /flat/points
      frame_joint_name: /flat/frame_joint_name
    frame:
      origin_lla:
      - 48.1
      - 11.6
      - 520.0
      output_crs: 25832
    extrinsics:
      l_gnss:
      - 0.1
      - 0.2
      - 0.3
      l_gnss_sigma: 0.0825
      estimate_l_gnss: false
      l_scanner:
      - 0.13
      - 0.23
      - 0.33
      l_scanner_sigma: 0.05625
      estimate_l_scanner: false
      boresight_rpy_deg:
      - 0.16
      - 0.26
      - 0.36
      boresight_sigma_deg: 0.705
      estimate_boresight: false
      encoder_offset_deg: 0.1
      l_base_imu:
      - 0.2
      - 0.3
      - 0.4
    imu:
      rate_hz: 0.01
      gyro_noise_density: 0.020125
      accel_noise_density: 0.03125
      gyro_bias_random_walk: 0.0400025
      accel_bias_random_walk: 0.050025
      gyro_bias_instability: 0.060025
      accel_bias_instability: 0.07025
      gyro_turn_on_bias_sigma: 0.08625
      accel_turn_on_bias_sigma: 0.1525
      gyro_scale_sigma_ppm: 1250.1
      accel_scale_sigma_ppm: 1250.11
      estimate_scale: false
      delay_s: 0.13
      delay_sigma_s: 0.1525
      estimate_delay: false
      gyro_scale_prior_ppm:
      - 0.25
      - 0.35
      - 0.45
      gyro_scale_prior_sigma_ppm:
      - 0.26
      - 0.36
      - 0.46
      gyro_bias_prior:
      - 0.27
      - 0.37
      - 0.47
      gyro_bias_prior_sigma:
      - 0.28
      - 0.38
      - 0.48
      gyro_saturation: 11.075
      accel_saturation: 97.71
    gnss:
      fixed_min_status: 3
      fixed_max_sigma_h: 0.2
      float_max_sigma_h: 0.6
      float_weight: 0.165
      cov_floor_sigma: 0.05625
      default_sigma_h: 0.085
      default_sigma_v: 0.12
      robust_loss: cauchy
      robust_threshold: 3.84
      correlated_fraction: 0.36
      correlation_time_s: 150.11
      bias_knot_spacing_s: 6.37
      holdout_every: 1
    lidar:
      time_convention: relative_ns
      time_field: t
      min_range: 1.28
      max_range: 100.04
      beam_divergence: 0.0504375
      segment: full
      segment_static_window_s: 1.57
      segment_min_rate_deg_s: 6.33
      segment_min_fraction: 0.4025
      segment_max_gap_s: 0.725
      feature_voxel: 1.36
      feature_min_voxel: 0.4325
      feature_min_points: 31
      feature_max_thickness: 0.165
      feature_inlier_sigma: 3.275
      feature_min_ratio: 0.2225
      feature_min_extent: 0.545
      feature_min_contrast: 1.18
      feature_max_incidence_deg: 100.19
      feature_min_solidity: 1.075
      match_max_angle_deg: 3.96
      match_max_distance: 0.4075
      match_local_distance: 0.2675
      match_radius: 0.24
      match_min_segments: 3
      plane_reject_sigma: 6.51
      plane_robust_loss: huber
      plane_robust_threshold: 4.03
      plane_outer_iterations: 5
      plane_round_max_iterations: 6
      plane_variance_components: true
      plane_reassociate_shift: 0.345
      plane_max_extent: 10.33
      feature_max_points: 200001
      trajectory_sample_hz: 1250.35
      workers: 5
    solver:
      knot_spacing_s: 0.01
      bias_knot_spacing_s: 1.27
      max_iterations: 23
      tolerance: 0.04000125
      min_cost_decrease: 0.0625
      outer_iterations: 4
      output_rate_hz: 250.07
      jerk_prior_density: 125.08
      angular_acceleration_prior_density: 12.59
      max_bias_sigma_knots: 13
      pose_sigma_samples: 34
      pose_sigma_rate_hz: 2.62
      covariance_coarse_spacing_s: 0.4425
      observable_max_sigma_ratio: 1.015
      variance_components: false
      variance_component_iterations: 11
      kf_alignment_window_s: 37.67
      kf_heading_hypotheses: 27
      kf_gate_chi2: 20.5275
      kf_max_rejections: 9
      kf_max_interval_s: 0.835
      kf_static_accel_std: 0.345
    live:
      lag_s: 6.26
      keyframe_rate_hz: 8.77
      reorder_buffer_s: 0.28
      path_decimation: 11
      publish_rate_hz: 62.55
      noise_inflation: 1.935
      bias_random_walk_factor: 2.57
      init_min_s: 3.83
      init_max_s: 37.59
      init_max_heading_sigma_deg: 2.6
      gnss_gate_chi2: 37.61
      gnss_reset_s: 3.87
      outage_s: 1.38
      estimate_imu_timing: false
      restart_keyframes: 3
      max_factor_slots: 5001
      path_max_poses: 5002
      diagnostics_rate_hz: 1.43
      nhc_enabled: true
      nhc_sigma_lateral_mps: 0.325
      nhc_sigma_vertical_mps: 0.335
      nhc_min_speed_mps: 0.845
      nhc_point_base:
      - 0.32
      - 0.42
      - 0.52
      max_time_jump_s: 1.49
    recorder:
      output_dir: flat_recordings
      topics:
      - /flat/t0
      - /flat/t1
      split_size_mb: 2560.03
      split_duration_s: 750.04
      min_free_space_mb: 1280.05
      process_on_stop: true
      flush_interval_s: 1.32
      reliable: true
    inputs:
      max_backward_s: 0.0725
      clock_jump_s: 1.27
      imu_max_gap_s: 1.28
      gnss_max_gap_s: 375.04
      encoder_max_gap_s: 12.55
      points_max_gap_s: 12.56
      max_bad_fraction: 0.035
