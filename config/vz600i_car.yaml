# kls_fusion parameters: VZ-600i on a car roof rack.
# One file for the nodes (--ros-args --params-file) and the CLI (--config).
# Units: SI (m, s, rad/s, m/s^2); names ending _deg / _ppm say otherwise.
# Mounting: x_imu = M_s x_scanner + l_s (l_s in IMU axes); GNSS antenna at l_gnss in IMU axes.
kls_fusion:
  ros__parameters:
    topics:
      imu: /imu/data
      gnss: /gnss/fix
      frame_angle: /scanner/frame_angle
      points: /scanner/points
    frame:
      output_crs: 0            # CRS of the output cloud: 0 = map ENU at the origin, an EPSG code or "EPSG:25832+7837"
      trajectory_frame: imu    # trajectory files of the imu (rotating head) or base_link (the platform)
    extrinsics:
      l_gnss: [0.12, -0.08, 0.42]
      l_gnss_sigma: 0.05
      estimate_l_gnss: true
      l_scanner: [0.0, 0.0, 0.12]
      l_scanner_sigma: 0.005
      estimate_l_scanner: true
      boresight_rpy_deg: [0.0, 0.0, 0.0]
      boresight_sigma_deg: 0.5
      estimate_boresight: true
    imu:
      # Allan-variance parameters of a low-cost MEMS IMU (IEEE 952):
      gyro:
        noise_density: 5.8e-5      # N, rad/s/sqrt(Hz)   (0.2 deg/sqrt(h))
        bias_random_walk: 1.0e-6   # K, rad/s^2/sqrt(Hz)
        bias_instability: 2.0e-5   # B, rad/s
        turn_on_bias_sigma: 5.0e-3
        scale_sigma_ppm: 1000.0
      accel:
        noise_density: 8.3e-4     # N, m/s^2/sqrt(Hz)   (0.05 m/s/sqrt(h))
        bias_random_walk: 2.0e-5  # K, m/s^3/sqrt(Hz)
        bias_instability: 2.0e-4  # B, m/s^2
        turn_on_bias_sigma: 5.0e-2
        scale_sigma_ppm: 1000.0
      delay_s: 0.0
      delay_sigma_s: 0.01
    gnss:
      fixed:
        max_sigma_h: 0.15
      floating:
        max_sigma_h: 0.5
        weight: 0.1
      robust:
        loss: huber
      correlated:
        # RTK errors are mostly slowly varying (multipath, residual atmosphere): this part of each
        # fix's variance is a Gauss-Markov bias with this correlation time, the rest white
        fraction: 0.7
        time_s: 120.0
    solver:
      knot_spacing_s: 0.0      # 0 = IMU period
      bias_knot_spacing_s: 1.0
      max_iterations: 20
    live:
      nhc:
        # vehicle motion constraints (non-holonomic): the point point_base moves along
        # base_link x; its lateral / vertical velocity in base_link axes is ~0 (1-sigma m/s)
        enabled: true
        sigma_lateral_mps: 0.1    # side slip, mount yaw misalignment
        sigma_vertical_mps: 0.1   # suspension pitch (dive, bounce) times speed
        min_speed_mps: 0.5        # below this (estimated speed) no constraint
        # the rear-axle centre from the head's axis (base_link origin), base_link axes, m:
        # measure it on the car (here: the axle 0.6 m ahead of and 1.75 m below the head,
        # the simulated car); at 0.9 rad/s of yaw every 0.1 m of error is 0.09 m/s sideways
        point_base: [0.6, 0.0, -1.75]
    standstill:
      # zero-velocity updates of the base at standstill (steps 2, 3, 6 and live); detected from the
      # gyro less the encoder's head rate and the base-axes specific force, confirmed by the GNSS
      enabled: false
      zupt_sigma: 0.003           # m/s, the base's velocity at rest (1-sigma per axis)
      rate_threshold: 0.01        # rad/s, RMS of the base's rate over window_s
      accel_threshold: 0.08       # m/s^2, SD of the base-axes specific force over window_s
      window_s: 1.0
      min_duration_s: 2.0
    control:
      # ground control in step 6: control surfaces (.csv / .geojson) or a static reference scan
      # (.las / .laz / .ply, with scan_pose); "" = none.  process --control FILE sets it.
      file: ""
      crs: ""                  # the file's CRS; "" = the GeoJSON's own, else the map frame
      check_ids: []            # items held out as check items: only evaluated, never adjusted
      max_distance: 0.15       # m, feature-to-surface gate along the normal (covers the GNSS datum error)
