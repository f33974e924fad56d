# The croptrail pipeline, one DVC stage per `croptrail` sub-command, per simulator preset.
# `make run` = install + `dvc repro`. Stages of later issues (refine, sequences, register, train,
# evaluate) are added as they land.
stages:
  simulate:
    foreach: [field, glasshouse]
    do:
      cmd: croptrail simulate --preset ${item} --out data/bags/${item} --preview reports/simulate/${item}.png
      params:
        - simulate
      outs:
        - data/bags/${item}
        - reports/simulate/${item}.png:
            cache: false
  extract:
    foreach: [field, glasshouse]
    do:
      cmd: croptrail extract data/bags/${item} --out data/${item}/raw.zarr
      deps:
        - data/bags/${item}
      params:
        - extract
      outs:
        - data/${item}/raw.zarr
  refine:
    foreach: [field, glasshouse]
    do:
      cmd: croptrail refine --raw data/${item}/raw.zarr --out data/${item}/poses.zarr --report reports/refine/${item}
      deps:
        - data/${item}/raw.zarr
      params:
        - refine
      outs:
        - data/${item}/poses.zarr
        - reports/refine/${item}/tum:
            cache: false
      metrics:
        - reports/refine/${item}/refine.json:
            cache: false
      plots:
        - reports/refine/${item}/plots:
            cache: false
  sequences:
    foreach: [field, glasshouse]
    do:
      cmd: croptrail sequences --raw data/${item}/raw.zarr --out data/${item}/sequences.zarr
      deps:
        - data/${item}/raw.zarr
      params:
        - sequences
      outs:
        - data/${item}/sequences.zarr
  register:
    # poses.zarr is the output of the refine stage
    foreach: [field, glasshouse]
    do:
      cmd: >-
        croptrail register --raw data/${item}/raw.zarr --poses data/${item}/poses.zarr
        --sequences data/${item}/sequences.zarr --out data/${item}/registration.zarr
      deps:
        - data/${item}/raw.zarr
        - data/${item}/poses.zarr
        - data/${item}/sequences.zarr
      params:
        - register
      outs:
        - data/${item}/registration.zarr
  train:
    # params evaluate.experiments x train.seeds x preset: one training per experiment and seed per preset
    # (train@field-unet-random-0, ...). UNet and T- models read no registration but depend on the store like the
    # ST ones (one matrix). Every train key but `seeds` is a dependency: adding a seed trains only the new ones.
    matrix:
      preset: [field, glasshouse]
      experiment: ${evaluate.experiments}
      seed: ${train.seeds}
    cmd: >-
      croptrail train --preset ${item.preset} --experiment ${item.experiment} --seed ${item.seed}
      --raw data/${item.preset}/raw.zarr --sequences data/${item.preset}/sequences.zarr
      --registration data/${item.preset}/registration.zarr
      --out checkpoints/${item.preset}/${item.experiment}/seed${item.seed}
    deps:
      - data/${item.preset}/raw.zarr
      - data/${item.preset}/sequences.zarr
      - data/${item.preset}/registration.zarr
    params:
      - train.width
      - train.size
      - train.batch_size
      - train.steps
      - train.epochs
      - train.lr
      - train.step_size
      - train.decay_steps
      - train.gamma
      - train.val_every
      - train.val_every_steps
      - train.patience
      - train.monitor
      - train.num_workers
      - train.cache
      - train.threads
      - train.accelerator
      - train.devices
      - train.strategy
      - train.precision
      - train.channels_last
      - train.compile
    outs:
      - checkpoints/${item.preset}/${item.experiment}/seed${item.seed}/best.ckpt
      - checkpoints/${item.preset}/${item.experiment}/seed${item.seed}/last.ckpt
      - checkpoints/${item.preset}/${item.experiment}/seed${item.seed}/model.json
    metrics:
      - checkpoints/${item.preset}/${item.experiment}/seed${item.seed}/dvclive/metrics.json:
          cache: false
    plots:
      - checkpoints/${item.preset}/${item.experiment}/seed${item.seed}/dvclive/plots/metrics:
          x: step
          cache: false
  train_ablations:
    # params evaluate.ablations x evaluate.ablation_seeds x preset: experiments with their own seed list (a profile
    # that gives Table I more seeds than Tables II/III, params-bench.yaml); empty by default (no stage).
    matrix:
      preset: [field, glasshouse]
      experiment: ${evaluate.ablations}
      seed: ${evaluate.ablation_seeds}
    cmd: >-
      croptrail train --preset ${item.preset} --experiment ${item.experiment} --seed ${item.seed}
      --raw data/${item.preset}/raw.zarr --sequences data/${item.preset}/sequences.zarr
      --registration data/${item.preset}/registration.zarr
      --out checkpoints/${item.preset}/${item.experiment}/seed${item.seed}
    deps:
      - data/${item.preset}/raw.zarr
      - data/${item.preset}/sequences.zarr
      - data/${item.preset}/registration.zarr
    params:
      - train.width
      - train.size
      - train.batch_size
      - train.steps
      - train.epochs
      - train.lr
      - train.step_size
      - train.decay_steps
      - train.gamma
      - train.val_every
      - train.val_every_steps
      - train.patience
      - train.monitor
      - train.num_workers
      - train.cache
      - train.threads
      - train.accelerator
      - train.devices
      - train.strategy
      - train.precision
      - train.channels_last
      - train.compile
    outs:
      - checkpoints/${item.preset}/${item.experiment}/seed${item.seed}/best.ckpt
      - checkpoints/${item.preset}/${item.experiment}/seed${item.seed}/last.ckpt
      - checkpoints/${item.preset}/${item.experiment}/seed${item.seed}/model.json
    metrics:
      - checkpoints/${item.preset}/${item.experiment}/seed${item.seed}/dvclive/metrics.json:
          cache: false
    plots:
      - checkpoints/${item.preset}/${item.experiment}/seed${item.seed}/dvclive/plots/metrics:
          x: step
          cache: false
  evaluate:
    foreach: [field, glasshouse]
    do:
      cmd: croptrail evaluate --preset ${item}
      deps:
        - data/${item}/raw.zarr
        - data/${item}/sequences.zarr
        - data/${item}/registration.zarr
        - checkpoints/${item}
      params:
        - evaluate
        - train.seeds
      outs:
        - reports/evaluate/${item}:
            cache: false
      metrics:
        - metrics/evaluate/${item}.json:
            cache: false
  robustness:
    # The ST models of the matrix with Δ swapped at test time (croptrail robustness): every pose source of the
    # registration store and the identity / shuffled controls, against the T and UNet models.
    foreach: [field, glasshouse]
    do:
      cmd: croptrail robustness --preset ${item}
      deps:
        - data/${item}/raw.zarr
        - data/${item}/poses.zarr
        - data/${item}/sequences.zarr
        - data/${item}/registration.zarr
        - checkpoints/${item}
      params:
        - robustness
        - train.seeds
      outs:
        - reports/robustness/${item}:
            cache: false
  predict:
    # The best ST model of the default matrix (params predict.experiment/seed: ST-Atte, random spacing, refined Δ,
    # seed 0) streamed over the eval
    # recordings (state carried, Δ from the refined poses on the fly) -> predictions.zarr, a Foxglove-ready MCAP and
    # an overlay video; --report scores streaming against the paper's N = 5 sequence mode on the same eval frames.
    foreach: [field, glasshouse]
    do:
      cmd: >-
        croptrail predict --preset ${item}
        --raw data/${item}/raw.zarr --poses data/${item}/poses.zarr
        --sequences data/${item}/sequences.zarr --registration data/${item}/registration.zarr --split eval
        --out data/${item}/predictions.zarr --mcap reports/predict/${item}/overlay.mcap
        --video reports/predict/${item}/overlay.mp4 --report reports/predict/${item}/modes
      deps:
        - data/${item}/raw.zarr
        - data/${item}/poses.zarr
        - data/${item}/sequences.zarr
        - data/${item}/registration.zarr
        - checkpoints/${item}/${predict.experiment}/seed${predict.seed}
      params:
        - predict
      outs:
        - data/${item}/predictions.zarr
        - reports/predict/${item}/overlay.mcap:
            cache: false
        - reports/predict/${item}/overlay.mp4:
            cache: false
        - reports/predict/${item}/modes/modes.md:
            cache: false
      metrics:
        - reports/predict/${item}/modes/modes.json:
            cache: false
