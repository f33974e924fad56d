# The URL every store of examples/object-storage/dvc.yaml lives under (no credentials here: they come from the
# environment and the provider's configuration).
stores: s3://my-lab-bucket/croptrail
