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
    # params evaluate.experiments x preset: the twelve trainings of Tables I-III per preset (train@field-unet-random, ...).
    # UNet/DeepLabV3 and T- models read no registration but depend on the store like the ST ones (one matrix).
    matrix:
      preset: [field, glasshouse]
      experiment: ${evaluate.experiments}
    cmd: >-
      croptrail train --preset ${item.preset} --experiment ${item.experiment}
      --raw data/${item.preset}/raw.zarr --sequences data/${item.preset}/sequences.zarr
      --registration data/${item.preset}/registration.zarr --out checkpoints/${item.preset}/${item.experiment}
    deps:
      - data/${item.preset}/raw.zarr
      - data/${item.preset}/sequences.zarr
      - data/${item.preset}/registration.zarr
    params:
      - train
    outs:
      - checkpoints/${item.preset}/${item.experiment}/best.ckpt
      - checkpoints/${item.preset}/${item.experiment}/last.ckpt
      - checkpoints/${item.preset}/${item.experiment}/model.json
    metrics:
      - checkpoints/${item.preset}/${item.experiment}/dvclive/metrics.json:
          cache: false
    plots:
      - checkpoints/${item.preset}/${item.experiment}/dvclive/plots/metrics:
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
      outs:
        - reports/evaluate/${item}:
            cache: false
      metrics:
        - metrics/evaluate/${item}.json:
            cache: false
