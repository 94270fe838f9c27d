"""Training losses of `G_M` (paper 3.4, appendix B): the masked target loss and the image-space
loss.

The target loss (MSE to the objective's target: v for diffusion, x0 for the flows) is restricted
to pixels with ground truth; where the diffusion space is coarser than
the pixels (SD latents) the mask is min-pooled, so a latent pixel counts only if every pixel under
it is known (nearest-neighbour downsampling leaks hole colours into the loss, appendix B).

Near t = 0 an image-space loss compares the predicted x0 with the ground truth on known pixels.
The default, `structural_loss`, needs no pretrained network: masked multi-scale SSIM plus a
gradient (finite-difference) L1 term. `lpips.LPIPS` is a drop-in replacement when VGG/LPIPS
weights are on disk. Both take (pred, target, mask) with images in [0, 1] and ignore every pixel
outside the mask.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def min_pool(mask: torch.Tensor, factor: int) -> torch.Tensor:
    """Downsample a {0, 1} mask by `factor`: an output pixel is 1 only if all its inputs are.

    mask : (B, 1, H, W) float, H and W multiples of factor; returns (B, 1, H / f, W / f)
    """
    if factor == 1:
        return mask
    if mask.shape[-1] % factor or mask.shape[-2] % factor:
        raise ValueError(
            f"mask side must be a multiple of the pooling factor {factor}, got "
            f"{tuple(mask.shape)}: use patch sizes divisible by the backbone's latent_scale"
        )
    return -F.max_pool2d(-mask, factor)


def masked_mse(v_pred: torch.Tensor, v_target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error || M_D (v_hat - v) ||^2 over the masked elements (v: the objective's
    target).

    v_pred, v_target : (B, C, h, w) float, diffusion space
    mask             : (B, 1, H, W) {0, 1} at pixel resolution (min-pooled to h x w when
                       H / h > 1), 1 = ground truth exists
    returns a scalar; 0 (still attached to the graph) when nothing is masked
    """
    if v_pred.shape != v_target.shape:
        raise ValueError(
            f"v_pred and v_target must match, got {tuple(v_pred.shape)}, {tuple(v_target.shape)}"
        )
    if mask.shape[-1] < v_pred.shape[-1]:
        raise ValueError(
            f"mask {tuple(mask.shape)} must be at pixel resolution, at least that of v "
            f"{tuple(v_pred.shape)}"
        )
    mask = min_pool(mask, mask.shape[-1] // v_pred.shape[-1])
    if mask.shape[0] != v_pred.shape[0] or mask.shape[-2:] != v_pred.shape[-2:]:
        raise ValueError(
            f"mask {tuple(mask.shape)} does not pool to the resolution of v {tuple(v_pred.shape)}"
        )
    squared = (v_pred - v_target).square() * mask
    return squared.sum() / (mask.sum() * v_pred.shape[1]).clamp(min=1.0)


def masked_ssim(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    window: int = 7,
    sigma: float = 1.5,
) -> torch.Tensor:
    """SSIM (Wang et al. 2004, Gaussian window) with local statistics over mask pixels only.

    pred, target : (B, C, H, W) float in [0, 1]; mask : (B, 1, H, W) {0, 1}
    Local means and (co)variances are mask-normalised Gaussian averages, and the SSIM map is
    averaged over mask pixels, so pixels outside the mask never enter. Returns a scalar in
    [-1, 1] (1: identical on the mask; 1 as well when the mask is empty).
    """
    c1, c2 = 0.01**2, 0.03**2
    x = torch.arange(window, dtype=pred.dtype, device=pred.device) - (window - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    kernel = (g[:, None] * g[None, :] / g.sum() ** 2)[None, None]  # (1, 1, k, k)
    channels = pred.shape[1]

    def blur(img: torch.Tensor) -> torch.Tensor:
        k = kernel.expand(img.shape[1], 1, window, window)
        return F.conv2d(img, k, padding=window // 2, groups=img.shape[1])

    weight = blur(mask).clamp(min=1e-6)

    def local_mean(img: torch.Tensor) -> torch.Tensor:
        return blur(img * mask) / weight

    mu_p, mu_t = local_mean(pred), local_mean(target)
    var_p = local_mean(pred * pred) - mu_p**2
    var_t = local_mean(target * target) - mu_t**2
    cov = local_mean(pred * target) - mu_p * mu_t
    ssim = ((2 * mu_p * mu_t + c1) * (2 * cov + c2)) / (
        (mu_p**2 + mu_t**2 + c1) * (var_p + var_t + c2)
    )
    count = mask.sum() * channels
    return torch.where(count > 0, (ssim * mask).sum() / count.clamp(min=1.0), 1.0)


def gradient_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean |d pred - d target| of horizontal and vertical finite differences whose two pixels
    are both in the mask. pred, target (B, C, H, W); mask (B, 1, H, W). Returns a scalar."""

    def diffs(img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return img[..., :, 1:] - img[..., :, :-1], img[..., 1:, :] - img[..., :-1, :]

    total = pred.new_zeros(())
    count = pred.new_zeros(())
    for dp, dt, dm in zip(diffs(pred), diffs(target), _pair_masks(mask), strict=True):
        total = total + ((dp - dt).abs() * dm).sum()
        count = count + dm.sum() * pred.shape[1]
    return total / count.clamp(min=1.0)


def structural_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    scales: int = 3,
    gradient_weight: float = 1.0,
) -> torch.Tensor:
    """The default image-space loss: (1 - mean masked SSIM over `scales` dyadic scales) plus
    `gradient_weight` x `gradient_loss` at full resolution.

    pred, target : (B, C, H, W) float in [0, 1]; mask : (B, 1, H, W) {0, 1}. The mean of per-scale
    SSIM simplifies MS-SSIM's product of contrast-structure terms. Coarser scales average-pool
    the images and min-pool the mask (H, W must be divisible by 2^(scales - 1)).
    """
    if pred.shape != target.shape or mask.shape != (pred.shape[0], 1, *pred.shape[2:]):
        raise ValueError(
            f"pred, target must be (B, C, H, W) and mask (B, 1, H, W), got {tuple(pred.shape)}, "
            f"{tuple(target.shape)}, {tuple(mask.shape)}"
        )
    ssim = []
    p, t, m = pred, target, mask
    for scale in range(scales):
        if scale:
            p, t, m = F.avg_pool2d(p, 2), F.avg_pool2d(t, 2), min_pool(m, 2)
        ssim.append(masked_ssim(p, t, m))
    return (1.0 - torch.stack(ssim).mean()) + gradient_weight * gradient_loss(pred, target, mask)


def _pair_masks(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Masks of horizontal and vertical pixel pairs with both pixels in `mask`."""
    return mask[..., :, 1:] * mask[..., :, :-1], mask[..., 1:, :] * mask[..., :-1, :]
