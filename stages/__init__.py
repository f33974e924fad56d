"""The pipeline's stages. Each sub-package exposes ``Config`` and ``run(config, ...)`` and knows no CLI."""
