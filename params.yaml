# croptrail parameters: one section per stage; `croptrail <stage> --params FILE` picks another file,
# command-line flags override these values. DVC tracks the same keys (dvc.yaml `params:`).

simulate:
  # The built-in default data set: per preset, 7 recordings of 12 s at 320x240 and 15 fps (~1260 frames, 210
  # labelled): 2 train, 1 val and 4 eval recordings (sequences.splits). Sized so that `make run` stays within 30
  # minutes from a fresh clone on a 2-core machine: at 640x480 (the D435i's size; real bags keep theirs) the data
  # stages alone took 17.5 min and the whole run ~55 min here (docs/measured.md).
  format: ros1            # ros1 | mcap | sqlite3
  recordings: 7
  duration: 12.0          # seconds per recording
  width: 320
  height: 240
  fps: 15.0               # RealSense D435i colour rate used for SB20/BUP20
  seed: 0
  label_every: 6          # sparse annotation: every 6th frame carries labels (30 per recording)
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
  # data (4 recordings x 180 frames, 320x240): 288 samples x 4 pairs x 4 sources ~ 4600 pairs, ~0.5 GB per preset.
  # sources: [wheel, refined, kiss_icp, rgbd_odom, gt]   # default: every source the poses store holds
  device: cpu             # cpu | cuda | auto (cuda: run with --workers 1)
  # batch_pairs: 1        # frame pairs per torch call; default 1 on the CPU (cache-friendly, ~2x batch 8), 16 on CUDA
  shard_samples: 8        # samples per shard file and per parallel job

train:
  # CPU-sized default, equal budgets: every experiment trains for the same number of optimizer steps (the
  # learning-rate schedule counts steps too), 2 seeds each (dvc.yaml's matrix: experiment x seed x preset).
  # Timings: see docs/measured.md. Step times: benchmarks/bench_train.py. The paper's: params-paper.yaml.
  # model, spacing, odometry and preset come from each DVC matrix item (--experiment, --seed, --preset).
  width: 0.0625           # channel multiplier 1/16 (UNet 4..64 channels, 0.14 M parameters); 1.0 = paper (34.5 M)
  size: [64, 48]          # network input W x H, multiples of 16 (the camera's 4:3; 96x64: the benchmark profile's); paper 640x480
  batch_size: 4           # paper: 6 (4 for the GRU models)
  steps: 80               # optimizer steps per training (~5 epochs of the 60 training samples)
  epochs: null            # or: a number of epochs (then leave steps null; both set: epochs cap the steps)
  lr: 0.001               # Adam (paper)
  step_size: 10           # StepLR period in epochs (epoch runs only: converted to steps)
  decay_steps: 40         # StepLR: x gamma every 40 steps
  gamma: 0.8
  val_every: 1            # epochs between validations (epoch runs only)
  val_every_steps: 40     # steps between validations (step runs)
  patience: 10            # early stopping: validations without a lower validation loss
  monitor: auto           # best checkpoint by wIoU (field) / mIoU (glasshouse), as the paper
  seeds: [0]              # every experiment once per seed; evaluate: mean, spread and intervals over them
                          # (claims need >= 3 seeds: params-bench.yaml)
  num_workers: 1          # one loader process beside the one torch thread (reads overlap compute in epoch 1)
  cache: true             # keep decoded, resized samples in memory: epochs after the first read nothing
  threads: 1              # torch threads. 1, not 2: on a shared 2-core machine OpenMP's spinning threads made a
                          # 2-thread step 3-8x slower whenever another process held a core (bench_train.py)
  accelerator: auto       # cpu here; a GPU when there is one
  devices: auto
  strategy: auto          # ddp: multi-GPU data parallel (devices: N, num_nodes: M)
  precision: 32-true      # bf16-mixed (CPU or GPU with bf16): 5-8x slower on this CPU (no native bf16); 16-mixed: CUDA only
  channels_last: false    # channels_last memory format: 0.99-1.06x of a step here (docs/measured.md)
  compile: false          # torch.compile: ST-Atte step 0.96x, UNet 0.81x, after a 3-10 s first step (not won back in 80 steps)

evaluate:
  # The experiment matrix: <model>-<spacing>[-<odometry>], one trained folder checkpoints/<preset>/<name>/seed<k>
  # per seed. dvc.yaml's train stage iterates over `experiments` x train.seeds x preset and train_ablations over
  # `ablations` x `ablation_seeds` x preset, so the tables and the trainings always agree. The default run trains the
  # paper's full matrix (12 experiments, Tables I-III) once (seed 0) per preset: every row of every table is filled,
  # and the claims table (claims.md) says that one seed cannot decide any claim. params-bench.yaml is the profile that
  # can (>= 5 seeds for Table I, 3 for the ablations). At 64x48 the wheel odometry's registration error (3.4 px at
  # 640x480) is below a pixel, so Table III says little at this size.
  experiments:
    - unet-random                 # Table I (random spacing; ST with refined odometry)
    - deeplabv3-random
    - t-gru-random
    - st-gru-random-refined
    - t-atte-random
    - st-atte-random-refined
    - t-gru-regular               # Table II (trained on regular spacing, tested on regular and random)
    - st-gru-regular-refined
    - t-atte-regular
    - st-atte-regular-refined
    - st-gru-random-wheel         # Table III (wheel against refined odometry)
    - st-atte-random-wheel
  ablations: []                   # more experiments with their own seeds (params-bench.yaml)
  ablation_seeds: [0]
  block_frames: null              # eval-side resampling unit: null = whole recordings (neighbouring frames overlap)
  claim_margin: 1.0               # points: margin of the claims' "no gain" / "loss" rules (stages/evaluate/claims.py)
  split: eval                     # held out; train / val need in_sample: true (the titles then say so)
  spacing: random                 # Tables I and III: trained and tested on random spacing
  regular: regular                # Table II: trained on regular spacing
  odometry: refined               # pose source of the ST models in Tables I and II
  ablation_odometry: wheel        # compared against `odometry` in Table III
  bootstrap: 1000                 # resamples of the eval blocks (95 % two-level intervals over seeds and blocks)
  batch_size: 8
  device: auto
  threads: 1                      # see train.threads
  panels: 3                       # eval samples in the qualitative figure (Fig. 5 style)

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
