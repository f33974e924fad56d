# croptrail with every zarr store on object storage (S3, GCS, MinIO, ...): copy this file, stores.yaml and the
# project's params.yaml into a DVC repository, set `stores` in stores.yaml, set the provider's usual variables
# (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL for a non-AWS server), then `dvc repro`.
#
# DVC 3 cannot track an output at a URL, so each store stage tracks its `--json` summary instead (a receipt,
# written once the store is committed: data_schema.storage.remote) and the next stages depend on the receipts. A stage
# re-runs when its params or an upstream receipt change; the stores themselves never go through DVC's cache.
# Bags, checkpoints and reports stay local (croptrail refuses URLs for them).
vars:
  - stores.yaml
stages:
  simulate:
    cmd: croptrail simulate --out bags
    params:
      - simulate
    outs:
      - bags
  extract:
    cmd: mkdir -p receipts && croptrail extract bags --out ${stores}/raw.zarr --json > receipts/extract.json
    deps:
      - bags
    params:
      - extract
    outs:
      - receipts/extract.json:
          cache: false
  refine:
    cmd: >-
      mkdir -p receipts && croptrail refine --raw ${stores}/raw.zarr --out ${stores}/poses.zarr
      --report reports/refine --json > receipts/refine.json
    deps:
      - receipts/extract.json
    params:
      - refine
    outs:
      - receipts/refine.json:
          cache: false
      - reports/refine:
          cache: false
  sequences:
    cmd: >-
      mkdir -p receipts && croptrail sequences --raw ${stores}/raw.zarr --out ${stores}/sequences.zarr
      --json > receipts/sequences.json
    deps:
      - receipts/extract.json
    params:
      - sequences
    outs:
      - receipts/sequences.json:
          cache: false
  register:
    cmd: >-
      mkdir -p receipts && croptrail register --raw ${stores}/raw.zarr --poses ${stores}/poses.zarr
      --sequences ${stores}/sequences.zarr --out ${stores}/registration.zarr --json > receipts/register.json
    deps:
      - receipts/extract.json
      - receipts/refine.json
      - receipts/sequences.json
    params:
      - register
    outs:
      - receipts/register.json:
          cache: false
  train:
    matrix:
      experiment: ${evaluate.experiments}
      seed: ${train.seeds}
    cmd: >-
      croptrail train --experiment ${item.experiment} --seed ${item.seed}
      --raw ${stores}/raw.zarr --sequences ${stores}/sequences.zarr --registration ${stores}/registration.zarr
      --out checkpoints/${item.experiment}/seed${item.seed}
    deps:
      - receipts/register.json
    params:
      - train
    outs:
      - checkpoints/${item.experiment}/seed${item.seed}/best.ckpt
      - checkpoints/${item.experiment}/seed${item.seed}/last.ckpt
      - checkpoints/${item.experiment}/seed${item.seed}/model.json
  evaluate:
    cmd: >-
      croptrail evaluate --raw ${stores}/raw.zarr --sequences ${stores}/sequences.zarr
      --registration ${stores}/registration.zarr --checkpoints checkpoints --out reports/evaluate
      --metrics metrics/evaluate.json
    deps:
      - receipts/register.json
      - checkpoints
    params:
      - evaluate
      - train.seeds
    outs:
      - reports/evaluate:
          cache: false
    metrics:
      - metrics/evaluate.json:
          cache: false
