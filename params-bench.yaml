# The benchmark profile: sized to decide the paper's claims on these 2 CPU cores, every training to convergence by
# the rule of models/trained/convergence.py. Its budget, data, seeds and experiment list are FIXED HERE BEFORE IT IS
# RUN and are not changed after looking at results; evaluate compares the params file of a run with this file
# (evaluate.profile) and claims.md says "not the registered profile" when they differ. Run it with
#   cp params-bench.yaml params.yaml && .venv/bin/python benchmarks/run_profile.py --jobs 2
# (two one-thread trainings side by side: 2.0x the steps per second of one two-thread training, measured here
# before the run: 120 ST-Atte steps took 57.9 s for two trainings side by side, 58.1 s for one with 2 threads).
# DVC caches every finished training, so a run that is cut short resumes where it stopped (run_profile.py again).
# Differs from params.yaml in simulate (more, smaller recordings), sequences.splits, train (input size, budget,
# seeds) and evaluate (ablations with their own seeds, profile); every other section is params.yaml's.
#
# How the budget was chosen (2026-12-25, before the run; data stages of this file, seed 0, one schedule probed to
# 720 steps with a validation every 40, read as every shorter budget: benchmarks/probe_convergence.py): under StepLR
# x0.8 every 60 steps, at 720 steps glasshouse UNet, T-GRU and ST-Atte and field UNet count as converged (gains
# over the last third +0.8, +0.6, +0.9, +0.1 points; glasshouse UNet and T-GRU for the first time, ST-Atte and field
# UNet from 560), DeepLabV3 on both presets too, field ST-Atte not yet (+1.1). A faster decay (every 48 steps, or
# every 40 over 480 steps) plateaued lower and was still rising at its end. 720 steps is also about the largest
# budget whose 96 trainings fit ~3 h on these cores (~0.27 s a recurrent step side by side), so some trainings may
# still be judged unconverged: the tables and claims name them.
# Earlier versions: 128x96 for 360 steps (would have needed ~3.5 h), then 96x64 for 180 steps (published at
# 797bf40; far from converged, on the earlier field preset).

simulate:
  # More training data rendered small: per preset 22 recordings of 10 s at 256x192 and 15 fps (12 train, 2 val,
  # 8 eval; sequences.splits.counts), labels every 6th frame (25 per recording: 200 labelled eval frames).
  format: ros1
  recordings: 22
  duration: 10.0
  width: 256
  height: 192
  fps: 15.0
  seed: 0
  label_every: 6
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
    counts: {train: rest, val: 2, eval: 8}

register:
  # Δ and z_j for every consecutive pair of every sample, per pose source and spacing mode. Default
  # data (4 recordings x 180 frames, 640x480): 288 samples x 4 pairs x 4 sources ~ 4600 pairs, ~2 GB per preset.
  # sources: [wheel, refined, kiss_icp, gt]   # default: every source the poses store holds
  device: cpu             # cpu | cuda | auto (cuda: run with --workers 1)
  # batch_pairs: 1        # frame pairs per torch call; default 1 on the CPU (cache-friendly, ~2x batch 8), 16 on CUDA
  shard_samples: 8        # samples per shard file and per parallel job

train:
  # Equal budgets: every experiment trains for the same number of optimizer steps (the learning-rate schedule
  # counts steps too); 5 seeds for Table I, evaluate.ablation_seeds for Tables II/III (dvc.yaml's matrices).
  # Timings: see README "Measured figures". Step times: benchmarks/bench_train.py. The paper's: params-paper.yaml.
  # model, spacing, odometry and preset come from each DVC matrix item (--experiment, --seed, --preset).
  width: 0.0625           # channel multiplier 1/16 (UNet 4..64 channels, 0.14 M parameters); 1.0 = paper (34.5 M)
  size: [96, 64]          # network input W x H, multiples of 16 (3:2; 64x48 and 128x96 keep the camera's 4:3); paper 640x480
  batch_size: 4           # paper: 6 (4 for the GRU models)
  steps: 720              # optimizer steps per training (9.6 epochs of the 300 training samples at batch 4)
  epochs: null            # or: a number of epochs (then leave steps null; both set: epochs cap the steps)
  lr: 0.001               # Adam (paper)
  step_size: 10           # StepLR period in epochs (epoch runs only: converted to steps)
  decay_steps: 60         # StepLR: x gamma every 60 steps (x0.07 by the end)
  gamma: 0.8
  val_every: 1            # epochs between validations (epoch runs only)
  val_every_steps: 40     # steps between validations (18 per training: the convergence rule reads them)
  patience: 10            # early stopping: validations without a lower validation loss
  monitor: auto           # best checkpoint by wIoU (field) / mIoU (glasshouse), as the paper
  seeds: [0, 1, 2, 3, 4]  # 5 seeds for the experiments of claims 1 and 2 (Table I)
  num_workers: 1          # one loader process beside the one torch thread (reads overlap compute in epoch 1)
  cache: true             # keep decoded, resized samples in memory: epochs after the first read nothing
  threads: 1              # torch threads. 1, not 2: on a shared 2-core machine OpenMP's spinning threads made a
                          # 2-thread step 3-8x slower whenever another process held a core (bench_train.py)
  accelerator: auto       # cpu here; a GPU when there is one
  devices: auto
  strategy: auto          # ddp: multi-GPU data parallel (devices: N, num_nodes: M)
  precision: 32-true      # bf16-mixed (CPU or GPU with bf16): 5-8x slower on this CPU (no native bf16); 16-mixed: CUDA only
  channels_last: false    # channels_last memory format: 0.99-1.06x of a step here (README "Measured figures")
  compile: false          # torch.compile: ST-Atte step 0.96x, UNet 0.81x, after a 3-10 s first step

evaluate:
  # The experiment matrix: <model>-<spacing>[-<odometry>], one trained folder checkpoints/<preset>/<name>/seed<k>
  # per seed. dvc.yaml's train stage iterates over `experiments` x train.seeds x preset and train_ablations over
  # `ablations` x `ablation_seeds` x preset, so the tables and the trainings always agree. The default run trains the
  # paper's full matrix (12 experiments, Tables I-III) once (seed 0) per preset: every row of every table is filled,
  # and the claims table (claims.md) says that one seed cannot decide any claim. params-bench.yaml is the profile that
  # can (>= 5 seeds for Table I, 3 for the ablations). At 96x64 the wheel odometry's registration error (3.4 px at
  # 640x480) is below a pixel, so Table III says little at this size.
  experiments:                    # Table I (claims 1, 2): train.seeds (5)
    - unet-random
    - deeplabv3-random
    - t-gru-random
    - st-gru-random-refined
    - t-atte-random
    - st-atte-random-refined
  ablations:                      # Tables II and III (claims 3, 4): ablation_seeds (3)
    - t-gru-regular
    - st-gru-regular-refined
    - t-atte-regular
    - st-atte-regular-refined
    - st-gru-random-wheel
    - st-atte-random-wheel
  ablation_seeds: [0, 1, 2]
  profile: params-bench.yaml      # this file: the run is compared with it (claims.md: registered profile or not)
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
  experiments: [st-atte-random-refined, st-gru-random-refined]
  baselines: [t-atte-random, t-gru-random, unet-random]
  controls: [identity, shuffled, plane]  # plane: the poses' motion over a flat scene at the median depth (no parallax)
  pose_noise: [[0.005, 0.25], [0.01, 0.5], [0.02, 1.0], [0.04, 2.0]]  # [m, deg] per frame pose, added to gt (else refined)
  bootstrap: 1000                 # resamples of the two-level (seeds x eval recordings) intervals

predict:
  # `croptrail predict`: a trained model over recordings frame by frame, its state carried (one frame in, one label
  # map out) -> predictions.zarr [+ --mcap overlay for Foxglove, --video]. --model, --raw [--poses] or --bag, and
  # --out name what runs on what (the DVC stage passes them per preset); a bag is extracted (and refined) with the
  # extract and refine sections above.
  experiment: st-atte-random-refined  # the model the DVC stage streams (--preset): the best ST model of the matrix
  seed: 0                         # ... its training seed
  odometry: null                  # pose source of Δ for ST models: refined | wheel | gt | kiss_icp | none (identity Δ,
                                  # with a warning); null = the one the model was trained with
  device: auto                    # auto | cpu | cuda
  size: null                      # network input [W, H]; null = the model's training size (model.json)
  threads: 1                      # see train.threads
  bootstrap: 1000                 # streaming vs sequence mode (--report): resamples of the eval images, paired
  bootstrap_seed: 0
  confidence: 0.95
