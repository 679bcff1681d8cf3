# kls_fusion parameters: VZ-600i on a backpack frame.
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
      estimate_l_scanner: true  # a mount held off its truth turns the scene against the GNSS (README, foot)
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
        # no vehicle motion constraints on foot: a walker's base sways sideways and bobs up
        # and down (0.1-0.2 m/s, simulated walker), and may step sideways
        enabled: false
    control:
      # ground control in step 6: control surfaces (.csv / .geojson) or a static reference scan
      # (.las / .laz / .ply, with scan_pose); "" = none.  process --control FILE sets it.
      file: ""
      crs: ""                  # the file's CRS; "" = the GeoJSON's own, else the map frame
      check_ids: []            # items held out as check items: only evaluated, never adjusted
      max_distance: 0.15       # m, feature-to-surface gate along the normal (covers the GNSS datum error)
