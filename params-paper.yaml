# Paper-scale parameters (Smitt et al. 2022, §IV-E) for a GPU machine. Use it for a single stage with
# `croptrail <stage> --params params-paper.yaml`, or for the whole pipeline with
# `cp params-paper.yaml params.yaml && dvc repro` (DVC reads params.yaml). Only simulate (more data), train
# and evaluate (the full matrix of 12 experiments) differ from params.yaml; the other sections are copies of it
# (tests/test_evaluate.py checks).
simulate:
  # Paper-scale simulated data: per preset, 8 recordings of 20 s at 640x480 and 15 fps (2400 frames, 240 labelled):
  # 3 train, 1 val, 4 eval recordings (sequences.splits.counts).
  format: ros1            # ros1 | mcap | sqlite3
  recordings: 8           # the paper's data: BUP20 279, SB20 143 labelled frames
  duration: 20.0          # seconds per recording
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

refine:
  # Wheel-initialised RGB-D odometry per frame pair (paper: Open3D): several starts at 1/downscale, the best by
  # the image cost continued at full resolution and polished by ICP; fused with wheel odometry and the gyro in
  # a GTSAM factor graph (robust RGB-D factors over consecutive and delta_max-gap pairs). Real-data figures:
  # benchmarks/bench_refine_real.py; simulator: benchmarks/bench_refine.py.
  method: hybrid          # hybrid | intensity | point_to_plane (Open3D tensor RGB-D odometry) | icp_point_to_plane | colored_icp
  polish: true            # point-to-plane ICP after the odometry (a candidate: kept only if it explains the images better)
  downscale: 4            # image downscale of the coarse stage (its basin); fine_iterations add full-resolution levels
  delta_max: 6            # largest frame gap of the sequences (paper: random spacing U{1..6})
  # fine_iterations: [3, 2]   # full-resolution pyramid (1/2, 1) after the coarse stage; [] = coarse only ([6, 3]: same RPE, -25 % speed)
  # starts: [prior, constant_velocity, identity, chain]
  # flying_pixel_jump: 0.04   # readings whose 3x3 neighbourhood spans > 4 % of their range are mixed edge pixels
  # depth_min: 0.1        # m; closer / farther depth is ignored
  # depth_trunc: 3.0      # m (D435i: noisy beyond ~3 m)
  # iterations: [10, 5]   # coarse odometry iterations per pyramid level, coarse to fine
  # chunk_frames: 24      # source frames per parallel job
  # icp: {block: 4, source_step: 2, max_correspondence: 0.02, iterations: 15}
  # gate:                 # pre-filter: which estimates enter the graph
  #   min_fitness: 0.3            # least share of source depth samples landing on matching target depth
  #   cost_tolerance: 0.02        # the estimate must explain the images at least as well as the prior (+2 %)
  #   prior_tail: 1.0e-9          # beyond this tail of the prior's noise model (chi-square, 6 dof): a gross failure
  #   geometric_retry: true       # a rejected estimate gets a geometry-only second try (glare, exposure jumps)
  # wheel_noise:          # used where the odometry messages carry no meaningful twist covariance
  #   {translation_floor: 0.002, translation_per_m: 0.08, translation_per_s: 0.01, lateral_ratio: 0.5, sync_error_s: 0.03,
  #    rotation_fraction: 0.1, rotation_per_m_deg: 2.0, rotation_per_s_deg: 0.5}
  # imu: {enabled: true, prior: true, factor: true, bias_deg_per_s: 0.15, max_disagreement_deg: 0.5}
  # kiss_icp: {enabled: true, voxel_size: 0.03, max_range: 3.5, wheel_prediction: true, tracking_ratio: 0.5, stride: 8}
  # graph: {fusion: factor_graph, gaps: null, gap_stride: 2, robust: cauchy, robust_k: 3.0, effective_samples: 100}

sequences:
  # N-frame samples ending on every labelled frame (paper §IV "Frames Sequencing", Eq. 8).
  length: 5               # N = 5 frames per sample (paper); loss only on the last, labelled one
  seed: 0                 # seeds every random draw: spacing gaps and the order recordings are split in
  start: clamp            # clamp (authors' code: indices < 0 -> 0, repeated first frame) | drop
  spacings:               # one group of sequences.zarr per mode
    regular:
      delta_max: 1        # consecutive frames
    random:
      delta_max: 6        # gaps ~ U{1..6} (paper); one seeded draw per labelled frame, as the authors
      variants: 1         # (more: extra draws per labelled frame, an augmentation; costs register time and memory)
  splits:
    by: recording         # recording (whole recordings, no leakage) | list (splits.lists: {train: [rec, rec#frame, rec@stamp_ns]})
    # whole recordings per split, in a seeded order: 4 eval recordings (120 labelled frames per preset), 1 for
    # validation, the rest for training (2 of the default 7). Or shares: fractions: {train: 0.7, val: 0.15, eval: 0.15}
    counts: {train: rest, val: 1, eval: 4}

register:
  # Δ and z_j for every consecutive pair of every sample, per pose source and spacing mode. Default
  # data (4 recordings x 180 frames, 640x480): 288 samples x 4 pairs x 4 sources ~ 4600 pairs, ~2 GB per preset.
  # sources: [wheel, refined, kiss_icp, rgbd_odom, gt]   # default: every source the poses store holds
  device: cpu             # cpu | cuda | auto (cuda: run with --workers 1)
  # batch_pairs: 1        # frame pairs per torch call; default 1 on the CPU (cache-friendly, ~2x batch 8), 16 on CUDA
  shard_samples: 8        # samples per shard file and per parallel job


train:
  # The paper's configuration: full-width networks at the camera resolution, 500 epochs validated every 5, one
  # sequence per labelled frame (sequences.spacings.random.variants 1, as the authors), so that regular- and
  # random-spacing trainings see the same number of samples and steps per epoch (Table II on equal budgets).
  width: 1.0              # UNet 64..1024 channels: 34.5 M parameters (ST-Atte SB20: 42.3 M)
  size: [640, 480]        # SB20's 640x480 (= size: sb20; the simulated glasshouse is 640x480 too)
  # size: bup20           # BUP20 as downloaded: the paper's H 704 x W 416 (= [416, 704]), bicubic RGB, nearest labels
  batch_size: 4           # paper: 6, 4 for the GRU models (one value for all here); per GPU with ddp
  steps: null             # the paper counts epochs
  epochs: 500
  lr: 0.001               # Adam
  step_size: 100          # StepLR x0.8 every 100 epochs (paper text; the authors' code: 10), stepped per step
  decay_steps: null       # (step_size epochs converted to optimizer steps)
  gamma: 0.8
  val_every: 5
  val_every_steps: null
  patience: 20            # early stopping after 20 validations (100 epochs) without a lower validation loss
  monitor: auto           # wIoU (field) / mIoU (glasshouse)
  seeds: [0, 1, 2]        # every experiment once per seed (the paper reports one run)
  num_workers: 8          # loader processes per GPU (Δ decoding and resizing happen there)
  cache: false            # the data set does not fit in memory at this size
  threads: null           # torch's choice
  accelerator: auto       # gpu
  devices: auto
  strategy: auto          # ddp for several GPUs / nodes (batch_size is per GPU; docs/scaling.md, "Multi-process and GPU training")
  precision: 32-true      # the paper's; bf16-mixed is ~2x faster on recent GPUs
  channels_last: false    # not measured on a GPU (this machine has none)
  compile: false          # not measured on a GPU; the compile time is paid once per training

evaluate:
  experiments:
    - unet-random
    - deeplabv3-random
    - t-gru-random
    - st-gru-random-refined
    - t-atte-random
    - st-atte-random-refined
    - t-gru-regular
    - st-gru-regular-refined
    - t-atte-regular
    - st-atte-regular-refined
    - st-gru-random-wheel
    - st-atte-random-wheel
  split: eval
  bootstrap: 1000
  spacing: random
  regular: regular
  odometry: refined
  ablation_odometry: wheel
  batch_size: 4
  device: auto
  num_workers: 4
  cache: false
  panels: 3

robustness:
  # `croptrail robustness` (stages/robustness): the ST models of the matrix scored with Δ swapped at test time: Δ from
  # every pose source the registration store holds (refined, wheel, kiss_icp, gt, ...) and three controls (identity:
  # no motion; shuffled: another sample's Δ, the same statistics with the wrong geometry), beside the T and UNet
  # models as flat lines; x = registration error against the ground truth's Δ where the store has one. Seeds:
  # train.seeds. -> reports/robustness/<preset>/registration.{md,json,png}
  experiments: [st-atte-random-refined]   # the bench profile tests ST-GRU too; here one model keeps make run short
  baselines: [t-atte-random, unet-random]
  controls: [identity, shuffled, plane]  # plane: the poses' motion over a flat scene at the median depth (no parallax)
  pose_noise: [[0.01, 0.5], [0.04, 2.0]]  # [m, deg] per frame pose, added to gt (else refined); the bench profile has 4 levels
  bootstrap: 1000                 # resamples of the two-level (seeds x eval recordings) intervals

predict:
  # `croptrail predict`: a trained model over recordings frame by frame, its state carried (one frame in, one label
  # map out) -> predictions.zarr [+ --mcap overlay for Foxglove, --video]. --model, --raw [--poses] or --bag, and
  # --out name what runs on what (the DVC stage passes them per preset); a bag is extracted (and refined) with the
  # extract and refine sections above.
  experiment: st-atte-random-refined  # the model the DVC stage streams (--preset): the best ST model of the matrix
  seed: 0                         # ... its training seed
  odometry: null                  # pose source of Δ for ST models: refined | wheel | gt | kiss_icp | rgbd_odom | none (identity Δ,
                                  # with a warning); null = the one the model was trained with
  device: auto                    # auto | cpu | cuda
  size: null                      # network input [W, H]; null = the model's training size (model.json)
  threads: 1                      # see train.threads
  bootstrap: 1000                 # streaming vs sequence mode (--report): resamples of the eval images, paired
  bootstrap_seed: 0
  confidence: 0.95
