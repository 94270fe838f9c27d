"""Evaluation metrics over images and patch sets.

- `image`: masked PSNR, Gaussian-window SSIM and mean absolute error between two images.
- `swd`: sliced Wasserstein distance between the Laplacian-pyramid patch distributions of two
  image sets, the network-free analogue of FID / CMMD.
- `networks`: LPIPS, FID, CMMD and DreamSim when the user supplies their networks as local ONNX
  files; each reports `available: false` with a reason when its file is absent.

All take linear float colours in [0, 1] (DESIGN.md, "Conventions"), unless a docstring says so.
"""
