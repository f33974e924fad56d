# Parameters of the field-nuisance study (studies/nuisances/dvc.yaml). Every command of the study runs in
# this folder and reads this file; sections not given here take croptrail's defaults (= the repository's
# params.yaml). Fixed before the study was first run (2026-12-24); not changed after looking at its results.

simulate:
  # Per data set 8 recordings of 10 s at 256x192 (4 train, 1 val, 3 eval), labels every 3rd frame (50 per recording:
  # 150 labelled eval frames). Every data set has the same seed: the same scenes, motion and sensor noise, and each
  # nuisance draws from its own random stream, so `--variant X` changes nothing but X.
  recordings: 8
  duration: 10.0
  width: 256
  height: 192
  fps: 15.0
  seed: 0
  label_every: 3
  colour:
    glare_probability: 0.0      # the soft flare blob of the camera model: off, so glare is the study's alone
    cast_shadows: 1.0           # the sunny variant (matched to real SB20 frames: benchmarks/bench_sim_colour.py)
  nuisances:
    glare: {probability: 0.3, min_coverage: 0.15, max_coverage: 0.30}  # ~30 % of frames, any frame
    blur: {probability: 0.1, frames: 3, min_px: 10.0, max_px: 30.0}     # bursts of 3 frames: ~25 % of frames
    exposure: {probability: 0.1, frames: 4, min_stops: 1.0, max_stops: 2.0}  # jumps of 4 frames: ~30 % of frames
    robot: {enabled: true}      # SB20's wheel at the right edge on every frame (its published run drew the earlier
                                # model: a disc in the bottom-right corner, on the earlier growth stage)

extract:
  stamps: header
  odom_gap_s: 0.25
  base_frame: base_link

refine:
  kiss_icp: {enabled: false}    # the cross-check only reports; Δ comes from the refined poses

sequences:
  length: 5
  seed: 0
  start: drop                   # every sample has a real history
  spacings:
    random: {delta_max: 6, variants: 1}
  splits:
    by: recording
    counts: {train: 4, val: 1, eval: 3}

register:
  sources: [refined]            # the one pose source the ST models use

train:
  # The default run's CPU budget (width 1/16, 96x64, 120 steps), the same for every arm.
  width: 0.0625
  size: [96, 64]
  batch_size: 4
  steps: 120
  decay_steps: 40
  gamma: 0.8
  val_every_steps: 40
  num_workers: 1
  cache: true
  threads: 1

nuisances:
  presets: [field]              # the nuisances are the sunny field's (SB20-like)
  datasets: [clean, shadow, robot, blur, exposure, glare]
  experiments: [unet-random, t-atte-random, st-atte-random-refined]
  seeds: [0, 1, 2]
  bootstrap: 1000
