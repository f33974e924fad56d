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
