# Every stage is a `hil` command (each runs its Prefect flow); `dvc repro` caches them and
# `dvc exp run -S train.epochs=50` runs an experiment. Lake outputs persist: the lake is write-once.
stages:
  demos:
    cmd: hil demos
    deps:
      - hil/capture/demonstrator.py
      - hil/capture/bags.py
      - hil/capture/record.py
      - hil/task.py
      - hil/geometry.py
      - flows/demos.py
    params:
      - demos.format
      - demos.poor_share
      - demos.noise.rate_hz
      - demos.noise.jitter_m
      - demos.noise.jitter_rad
      - demos.noise.distortion_m
      - demos.noise.distortion_length_m
      - demos.noise.dropout_rate
      - demos.noise.glitch_rate
      - demos.noise.glitch_m
      - demos.dtec.origin
      - demos.dtec.yaw_deg
      - demos.sets
      - demos.calibration.tile
      - demos.calibration.readings
      - demos.calibration.seed
      - demos.calibration.outlier_rate
      - demos.calibration.hold_rotation_deg
      - demos.calibration.locations
      - lake.url
      - lake.endpoint_url
    outs:
      - data/incoming
      - data/lake/demos:
          persist: true

  ingest:
    cmd: hil ingest --from-lake --out data/ingested
    deps:
      - hil/ingest.py
      - hil/lake/catalog.py
      - hil/lake/store.py
      - hil/federated.py
      - flows/ingest.py
      - data/lake/demos
    params:
      - assemble.datasets
      - demos.sets
      - ingest.topic
      - ingest.field
      - ingest.child_frame
    outs:
      - data/ingested

  calibrate:
    # One artifact per site of demos.sets, from that site's recording: data/calibration/<site>.json
    cmd: hil calibrate --incoming data/incoming/calibration --out data/calibration --metrics data/metrics/calibration.json
    deps:
      - hil/calibration.py
      - hil/capture/record.py
      - hil/task.py
      - flows/calibrate.py
      - data/incoming/calibration
    params:
      - demos.sets
      - demos.format
      - demos.calibration.locations
      - demos.calibration.tile
      - calibrate.method
      - calibrate.outlier_threshold_m
      - calibrate.correction
      - calibrate.correction_length_m
      - calibrate.correction_amplitude_m
      - calibrate.correction_noise_m
    outs:
      - data/calibration
      - data/lake/calibrations:
          persist: true
    metrics:
      - data/metrics/calibration.json:
          cache: false

  assemble:
    cmd: hil assemble --out data/datasets
    deps:
      - hil/federated.py
      - hil/trajectory.py
      - hil/calibration.py
      - hil/task.py
      - flows/assemble.py
      - data/ingested
      - data/calibration
    params:
      - trajectory.filter
      - trajectory.window
      - trajectory.threshold_m
      - trajectory.steps_per_primitive
      - trajectory.spike_m
      - trajectory.interp
      - assemble.transform
      - assemble.set_radius_m
      - assemble.clearance_m
      - assemble.contact_tol_m
      - assemble.datasets
      - demos.sets
    outs:
      - data/datasets

  train:
    cmd: hil train --out data/models
    deps:
      - hil/train.py
      - hil/tracking.py
      - hil/skills/reactive.py
      - hil/skills/sequential.py
      - hil/skills/baselines.py
      - hil/skills/policy.py
      - hil/skills/strategies.py
      - hil/geometry.py
      - hil/task.py
      - hil/lake/store.py
      - flows/train.py
      - data/datasets
    params:
      - train.datasets
      - train.epochs
      - train.latent_dim
      - train.hidden
      - train.lr
      - train.beta
      - train.batch_size
      - train.folds
      - train.seed
      - train.gru_hidden
      - train.gru_epochs
      - train.gru_class_weight
      - train.sequencer_pool
      - train.samples
      - train.sample_prior
      - train.gmr_components
      - train.ridge
      - train.strategy_primitives
      - train.strategy_threshold_m
    outs:
      - data/models
      - data/lake/knowledge:
          persist: true
    metrics:
      - data/metrics/train.json:
          cache: false
    plots:
      - data/plots/train_error_vs_epochs.csv:
          cache: false
          x: epoch
          y: train_rmse_m
          template: linear

  execute:
    cmd: hil execute --models data/models --out data/eval
    deps:
      - hil/robot/kinematics.py
      - hil/robot/sim.py
      - hil/robot/execute.py
      - hil/robots/kuka_kr120
      - hil/skills/policy.py
      - hil/skills/reactive.py
      - hil/skills/sequential.py
      - hil/trajectory.py
      - hil/task.py
      - hil/geometry.py
      - hil/tracking.py
      - flows/execute.py
      - data/models
    params:
      - execute.datasets
      - execute.trials
      - execute.seed
      - execute.key_frames
      - execute.locations
      - execute.tile
      - execute.pickup_noise_m
      - execute.calibration_noise_m
      - execute.success_tolerance_m
      - execute.level_tolerance_deg
      - execute.stand
      - execute.control_rate_hz
      - execute.approach_m
      - execute.approach_s
      - execute.clearance_m
      - execute.final_approach_m
      - execute.draws
      - execute.robot.urdf
      - execute.robot.base
      - execute.robot.base_yaw_deg
      - execute.robot.tool_frame
      - execute.robot.tcp_offset_m
      - execute.robot.seed_deg
      - execute.robot.wrist_joint
      - execute.robot.wrist_singular_deg
      - execute.robot.limit_margin_deg
      - execute.robot.max_jump_deg
      - execute.robot.ik_tolerance_m
      - execute.robot.velocity_scale
      - execute.robot.joint_force_nm
      - trajectory.filter
      - trajectory.window
      - trajectory.threshold_m
      - trajectory.spike_m
      - trajectory.interp
    outs:
      - data/eval
    metrics:
      - data/metrics/execution.json:
          cache: false

  report:
    cmd: hil report
    deps:
      - hil/evaluate.py
      - data/metrics/train.json
      - data/metrics/execution.json
      - data/calibration
      - data/datasets
      - data/models
      - data/eval
    outs:
      - reports
