# Every tunable of the pipeline, one section per stage (validated by hil/config.py: unknown keys fail).
demos:
  format: ros1
  poor_share: 0.2          # extra poor demonstrations (touching the grid) per set, as a share of count
  noise:
    rate_hz: 90.0
    jitter_m: 0.0005       # VIVE static jitter
    jitter_rad: 0.002
    distortion_m: 0.003    # smooth systematic distortion over the room
    distortion_length_m: 1.5
    dropout_rate: 0.002
    glitch_rate: 0.001
    glitch_m: 0.05
  dtec:
    origin: [1.2, -0.4, 0.0]
    yaw_deg: 12.0
  sets:
    - {name: d1, location: [2.95, 1.5, 2.0], tile: 2x2, count: 5, seed: 1, site: site-a, demonstrator: worker-1}
    - {name: d2, location: [2.95, 1.5, 2.0], tile: 1x1, count: 5, seed: 2, site: site-a, demonstrator: worker-2}
    - {name: d3, location: [3.5, 1.5, 2.0], tile: 2x2, count: 5, seed: 3, site: site-b, demonstrator: worker-3}
  calibration:              # one recording per site of the sets, in that site's room (its tracker distortion)
    tile: 2x2
    readings: 728
    seed: 7                  # combined with the site name: each site's recording has its own noise
    outlier_rate: 0.01
    hold_rotation_deg: 0.15  # jig orientation error per calibration hold
    locations: {}            # site -> cell to calibrate at; default: the site's first set location

lake:
  url: data/lake           # or s3://bucket/prefix (HIL_LAKE_URL overrides)
  endpoint_url: null       # AWS_ENDPOINT_URL overrides
  min_demos: 5
  near_radius_m: 0.8
  retries: 3              # per S3 request after the first attempt (botocore standard mode)
  timeout_s: 20.0          # S3 connect and read timeout per attempt
  workers: 8              # threads reading demos/*.json when listing
  cache_dir: .cache/lake  # local copies of S3 metadata, keyed by ETag (null = off)

ingest:
  topic: null
  field: null
  child_frame: null

calibrate:
  method: robust
  outlier_threshold_m: 0.01
  correction: true           # GP correction of the rigid fit's residuals (room distortion): method robust+gp; false = rigid only
  correction_length_m: 1.5
  correction_amplitude_m: 0.003
  correction_noise_m: 0.0005

trajectory:
  filter: adaptive
  window: 0.1
  threshold_m: 0.002
  steps_per_primitive: 32
  spike_m: 0.01            # tracker glitches (far from the running median) are re-interpolated
  interp: linear           # segment resampling of positions: linear | cubic (orientations: slerp)

assemble:
  transform: se3            # eq1 (paper: translate by new - old location) | se3 (rotated grids too)
  set_radius_m: 0.05       # a named demo set resolves to demos within this radius of its location
  clearance_m: 0.005       # in transit the measured tile must clear the target grid by this much
  contact_tol_m: 0.005     # lower/release rest on the flanges: measured poses may penetrate this much (angular jitter x half tile width + calibration residual)
  datasets:
    D1: {sets: [d1], target: [2.95, 1.5, 2.0], target_tile: 2x2}
    D2: {sets: [d1, d2], target: [2.95, 1.5, 2.0], target_tile: 2x2}
    D3: {sets: [d1, d2, d3], target: [2.95, 1.5, 2.0], target_tile: 2x2}

train:
  datasets: [D1, D2, D3]
  epochs: 500
  latent_dim: 8             # VAE and PPCA latent size (the VAE's held-out prior mean does not depend on it)
  hidden: 128
  lr: 0.003
  beta: 0.001
  batch_size: 64
  folds: 5
  sampled_folds: 1          # folds per primitive whose held-out demos are also scored on samples, no strategy given (NLL, minADE@6, coverage); each trains a VAE
  seed: 0
  gru_hidden: 32
  gru_epochs: 1000         # full-batch Adam steps of the sequencer (counting tiles in a 3-cell task needs ~1000)
  sequencer_pool: [D1, D2, D3]  # the sequencer also learns from these datasets' primitive sequences (held-out demos excluded everywhere); [] = own demos only
  gru_class_weight: balanced  # sequencer loss per next primitive: balanced (inverse frequency: a rare adjust is decided by its observation) | none
  samples: 16             # K samples per primitive for the rollout's uncertainty
  sample_prior: aggregate  # VAE samples: z about the prior mean with the demos' posterior spread | standard = N(0, I)
  gmr_components: 6        # Gaussians of the GMR baseline
  ridge: auto              # ridge on the linear context trend (VAE prior mean, PPCA latent): auto = leave-one-out
  strategy_primitives: [tilt, insert]  # demos grouped by how they pass the grid (hil/skills/strategies.py)
  strategy_threshold_m: 0.15           # RMS distance within one demonstrated strategy (0 = one for all)
  max_grid_penetration_m: 0.02  # the policy's samples keep their tile at most this deep in a T-bar of their cell in tilt/insert/level, redrawn inside the model (null = off)
  feasible_candidates: 16       # samples the policy draws at most for that; none passing: the shallowest

execute:
  datasets: [D1, D3]
  trials: 50
  seed: 0
  key_frames: 3            # failed trials per task rendered (pybullet) at the moment of failure, for the report
  locations:
    original: [2.95, 1.5, 2.0]
    new: [3.5, 1.5, 2.0]
  tile: 2x2
  pickup_noise_m: 0.01
  calibration_noise_m: 0.0005
  success_tolerance_m: 0.005
  level_tolerance_deg: 1.0
  stand: [2.4, 0.9, 1.75]  # the robot's pick-up (lift table, tile centre), 1.9 m from the base like the cells; the worker's (2.0, 0.4, 1.0) is out of reach tool-up
  control_rate_hz: 80.0    # IK waypoints per second of object path (at 20 Hz the level's wrist roll near A5 ~ -7 deg steps > max_jump_deg)
  approach_m: 0.12         # tool comes up to the tile from below, and retracts, this far
  approach_s: 1.0
  clearance_m: 0.003        # the tile's path is pushed this far clear of the T-bars in tilt/insert/level (0 = off)
  final_approach_m: 0.05    # the last this far of the descent onto the flanges is vertical, at the path's own end pose (0 = off)
  placement_check_m: 0.02   # a sample whose tile path ends farther than this from the cell's target is rejected before anything moves
  graze_tolerance_m: 0.02   # a sample whose tile path (after clear_grid) passes deeper than this into a T-bar is replaced; shallower ones the physics places (bench/forecast_proxies.py)
  site_offset_m: [0.0, 0.0, 0.0]  # the grid as installed, off the task's (design) location: the physics has it there, the robot's model not (hil task --ifc measures it by AprilTag)
  draws: 8                  # latent samples per policy trial: one the robot's checks reject (no plan, tile deeper into a T-bar than graze_tolerance_m, arm into the grid or stand) is replaced before anything moves (1 = never)
  forecast_samples: 8       # policy samples put through the robot's checks before a task's trials: its predicted P(success) (0 = reach check only)
  strategy_samples: 4       # sampled trials per demonstrated strategy the choice checks: the one accepted most often on its first sample runs (0 = the most demonstrated that passes)
  robot:
    urdf: null             # null = the shipped KUKA KR120 R2500 PRO
    base: [3.6, -0.6, 0.0]  # 1.8-1.9 m from the cells: elbow low and forearm clear of the grid; at (3.2, 0.7) the wrist/forearm hit it
    base_yaw_deg: 0.0
    tool_frame: tool0
    tcp_offset_m: 0.2      # suction plate: keeps the wrist (link_5) under the flanges while the tool passes the opening
    seed_deg: [-107.0, -16.0, -114.0, 0.0, 40.0, 107.0]
    wrist_joint: 4         # A5: |A5| < wrist_singular_deg is reported as a wrist singularity
    wrist_singular_deg: 2.0
    limit_margin_deg: 1.0
    max_jump_deg: 15.0     # larger joint step between IK waypoints = branch switch (unreachable)
    ik_tolerance_m: 1.0e-5
    velocity_scale: 0.9    # share of the URDF joint velocity limits used by the time parameterisation
    joint_force_nm: 20000.0

task:                      # what `hil task` asks of the learned skill before it moves
  min_success_probability: 0.8  # below this predicted P(success) it abstains and requests demonstrations
  abstain_request: 5            # demonstrations it then requests

runtime:                   # where the independent work of the stages runs (results do not depend on it)
  task_runner: local       # local: `workers` processes here | dask: a Dask cluster (runtime.dask_address)
  workers: 2
  dask_address: null       # tcp://host:8786 of an existing scheduler ($HIL_DASK_ADDRESS overrides); null = a local Dask cluster
