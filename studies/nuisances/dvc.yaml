# The field-nuisance study as an ordinary DVC pipeline of croptrail's own stages: per nuisance a data set
# simulated from the same seed as the clean one (only the nuisance differs), extracted, refined, sequenced and
# registered; UNet, T-Atte and ST-Atte trained on the clean data set and on each nuisance's, nuisances.seeds seeds
# each; `croptrail nuisances` scores every arm. Commands run here (wdir), so they read this folder's params.yaml.
#   dvc repro studies/nuisances/dvc.yaml        (from the repository root; cached and resumable like the main one)
stages:
  simulate:
    matrix:
      preset: ${nuisances.presets}
      variant: ${nuisances.datasets}
    cmd: croptrail simulate --preset ${item.preset} --variant ${item.variant} --out data/bags/${item.preset}-${item.variant}
    params:
      - simulate
    outs:
      - data/bags/${item.preset}-${item.variant}
  extract:
    matrix:
      preset: ${nuisances.presets}
      variant: ${nuisances.datasets}
    cmd: croptrail extract data/bags/${item.preset}-${item.variant} --out data/${item.preset}-${item.variant}/raw.zarr
    deps:
      - data/bags/${item.preset}-${item.variant}
    params:
      - extract
    outs:
      - data/${item.preset}-${item.variant}/raw.zarr
  refine:
    matrix:
      preset: ${nuisances.presets}
      variant: ${nuisances.datasets}
    cmd: >-
      croptrail refine --raw data/${item.preset}-${item.variant}/raw.zarr
      --out data/${item.preset}-${item.variant}/poses.zarr --report reports/refine/${item.preset}-${item.variant}
    deps:
      - data/${item.preset}-${item.variant}/raw.zarr
    params:
      - refine
    outs:
      - data/${item.preset}-${item.variant}/poses.zarr
      - reports/refine/${item.preset}-${item.variant}:
          cache: false
  sequences:
    matrix:
      preset: ${nuisances.presets}
      variant: ${nuisances.datasets}
    cmd: >-
      croptrail sequences --raw data/${item.preset}-${item.variant}/raw.zarr
      --out data/${item.preset}-${item.variant}/sequences.zarr
    deps:
      - data/${item.preset}-${item.variant}/raw.zarr
    params:
      - sequences
    outs:
      - data/${item.preset}-${item.variant}/sequences.zarr
  register:
    matrix:
      preset: ${nuisances.presets}
      variant: ${nuisances.datasets}
    cmd: >-
      croptrail register --raw data/${item.preset}-${item.variant}/raw.zarr
      --poses data/${item.preset}-${item.variant}/poses.zarr --sequences data/${item.preset}-${item.variant}/sequences.zarr
      --out data/${item.preset}-${item.variant}/registration.zarr
    deps:
      - data/${item.preset}-${item.variant}/raw.zarr
      - data/${item.preset}-${item.variant}/poses.zarr
      - data/${item.preset}-${item.variant}/sequences.zarr
    params:
      - register
    outs:
      - data/${item.preset}-${item.variant}/registration.zarr
  train:
    # one training per preset x data set (clean and each nuisance: the arms' training data) x experiment x seed
    matrix:
      preset: ${nuisances.presets}
      variant: ${nuisances.datasets}
      experiment: ${nuisances.experiments}
      seed: ${nuisances.seeds}
    cmd: >-
      croptrail train --preset ${item.preset} --experiment ${item.experiment} --seed ${item.seed}
      --raw data/${item.preset}-${item.variant}/raw.zarr --sequences data/${item.preset}-${item.variant}/sequences.zarr
      --registration data/${item.preset}-${item.variant}/registration.zarr
      --out checkpoints/${item.preset}-${item.variant}/${item.experiment}/seed${item.seed}
    deps:
      - data/${item.preset}-${item.variant}/raw.zarr
      - data/${item.preset}-${item.variant}/sequences.zarr
      - data/${item.preset}-${item.variant}/registration.zarr
    params:
      - train
    outs:
      - checkpoints/${item.preset}-${item.variant}/${item.experiment}/seed${item.seed}/best.ckpt
      - checkpoints/${item.preset}-${item.variant}/${item.experiment}/seed${item.seed}/last.ckpt
      - checkpoints/${item.preset}-${item.variant}/${item.experiment}/seed${item.seed}/model.json
    metrics:
      - checkpoints/${item.preset}-${item.variant}/${item.experiment}/seed${item.seed}/dvclive/metrics.json:
          cache: false
  score:
    foreach: ${nuisances.presets}
    do:
      cmd: croptrail nuisances --preset ${item}
      deps:
        - data
        - checkpoints
      params:
        - nuisances
      outs:
        - reports/${item}:
            cache: false
