"""Torch building blocks of the segmentation models (no file I/O; never imports stages or pipeline).

- :mod:`models.unet` — UNet baseline with the decoder fusion levels F0..F3 (~34.5 M parameters at width 1).
- :mod:`models.deeplab` — DeepLabV3 on a ResNet-50 (output stride 8/16, ASPP), trained from scratch.
- :mod:`models.registration` — shift matrices Δ and the z-buffered feature warp (paper §III-A/B).
- :mod:`models.recurrent` — ConvGRU, SSMA and the wrapper making T-/ST-GRU and T-/ST-Atte;
  ``build_model(name, num_classes, preset, width)`` builds any of the six models by name.
- :mod:`models.losses`, :mod:`models.metrics` — weighted cross-entropy, confusion-matrix IoU / mIoU / wIoU.

Submodules are imported explicitly (``from models.recurrent import build_model``) so that a user of the
registration alone does not load the networks.
"""
