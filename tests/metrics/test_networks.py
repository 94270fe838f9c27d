"""Network metrics through ONNX files: tiny random torch networks are exported inside the test and
their metric values are checked against the same networks run in torch."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from stages.figures import linear_to_srgb
from stages.metrics.networks import (
    NetworkMetric,
    cmmd,
    dreamsim,
    fid,
    frechet_distance,
    lpips,
    mmd_rbf,
    run_onnx,
)


class Features(torch.nn.Module):
    """(N, 3, H, W) -> (N, 8): one strided conv, ReLU, global average."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 8, 3, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.conv(x)).mean(dim=(2, 3))


class Distance(torch.nn.Module):
    """(x, y) -> (N,): mean squared difference of conv features, an LPIPS-shaped network."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 4, 3)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return ((self.conv(x) - self.conv(y)) ** 2).mean(dim=(1, 2, 3))


def _randomise(net: torch.nn.Module, seed: int) -> torch.nn.Module:
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(0.5 * torch.randn(p.shape, generator=generator))
    return net.eval()


def _export(net, example, path: Path, names: list[str], dynamic: dict) -> Path:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter warns it is legacy
        torch.onnx.export(
            net,
            example,
            str(path),
            dynamo=False,
            input_names=names,
            output_names=["out"],
            dynamic_axes=dynamic,
        )
    return path


@pytest.fixture(scope="module")
def nets(tmp_path_factory) -> dict:
    folder = tmp_path_factory.mktemp("onnx")
    features, distance = _randomise(Features(), 0), _randomise(Distance(), 1)
    x = torch.zeros(2, 3, 32, 32)
    return {
        "features": features,
        "distance": distance,
        # fixed 32 x 32 input, dynamic batch
        "features_path": _export(
            features, (x,), folder / "f.onnx", ["images"], {"images": {0: "n"}}
        ),
        # fixed batch of 4
        "features_b4_path": _export(
            features, (torch.zeros(4, 3, 32, 32),), folder / "f4.onnx", ["images"], {}
        ),
        # dynamic batch and size
        "distance_path": _export(
            distance,
            (x, x),
            folder / "d.onnx",
            ["x", "y"],
            {"x": {0: "n", 2: "h", 3: "w"}, "y": {0: "n", 2: "h", 3: "w"}},
        ),
    }


def _uint8_images(seed: int, n: int, size: int = 32) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def _torch_run(net, *images_nhwc_srgb: np.ndarray) -> np.ndarray:
    tensors = [
        torch.from_numpy(np.ascontiguousarray(i.transpose(0, 3, 1, 2))).float()
        for i in images_nhwc_srgb
    ]
    with torch.no_grad():
        return net(*tensors).double().numpy()


def test_features_match_torch_for_uint8_and_linear_inputs(nets):
    images = _uint8_images(0, 5)
    got = run_onnx(nets["features_path"], images)
    np.testing.assert_allclose(got, _torch_run(nets["features"], images / 255.0), atol=1e-5)
    linear = np.random.default_rng(1).random((3, 32, 32, 3))
    got = run_onnx(nets["features_path"], linear, batch_size=2)
    np.testing.assert_allclose(got, _torch_run(nets["features"], linear_to_srgb(linear)), atol=1e-5)


def test_fixed_batch_network_is_padded_and_trimmed(nets):
    images = _uint8_images(2, 6)
    got = run_onnx(nets["features_b4_path"], images)
    assert got.shape == (6, 8)
    np.testing.assert_allclose(got, _torch_run(nets["features"], images / 255.0), atol=1e-5)


def test_inputs_are_resized_to_a_fixed_network_size(nets):
    big = _uint8_images(3, 2, size=64)
    assert run_onnx(nets["features_path"], big).shape == (2, 8)


def test_fid_matches_frechet_distance_of_torch_features(nets):
    a, b = _uint8_images(4, 24), _uint8_images(5, 20) // 2
    result = fid(nets["features_path"], a, b)
    expected = frechet_distance(
        _torch_run(nets["features"], a / 255.0), _torch_run(nets["features"], b / 255.0)
    )
    assert result.available and result.model == "f.onnx"
    assert result.value == pytest.approx(expected, rel=1e-4)
    assert expected > 0.1
    assert abs(fid(nets["features_path"], a, a).value) < 1e-6


def test_frechet_distance_of_one_dimensional_gaussians():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((4000, 1))
    a, b = 1.0 + 2.0 * x, -0.5 + 3.0 * x
    # (mu_a - mu_b)^2 + (s_a - s_b)^2 with sample statistics of one shared x
    s = np.std(x, ddof=1)
    mu = x.mean()
    expected = ((1.0 + 2.0 * mu) - (-0.5 + 3.0 * mu)) ** 2 + (2.0 * s - 3.0 * s) ** 2
    assert frechet_distance(a, b) == pytest.approx(expected, rel=1e-9)


def test_cmmd_matches_direct_mmd_of_normalised_torch_embeddings(nets):
    a, b = _uint8_images(6, 10), _uint8_images(7, 12) // 3
    fa = _torch_run(nets["features"], a / 255.0)
    fb = _torch_run(nets["features"], b / 255.0)
    fa, fb = (
        fa / np.linalg.norm(fa, axis=1, keepdims=True),
        fb / np.linalg.norm(fb, axis=1, keepdims=True),
    )

    def k(p, q):
        return np.exp(-((p[:, None] - q[None]) ** 2).sum(-1) / 200.0).mean()

    expected = 1000.0 * (k(fa, fa) + k(fb, fb) - 2 * k(fa, fb))
    result = cmmd(nets["features_path"], a, b)
    assert result.value == pytest.approx(expected, rel=1e-4)
    assert result.value > 0
    assert cmmd(nets["features_path"], a, a).value == 0.0
    assert mmd_rbf(fa, fa) == 0.0


def test_lpips_and_dreamsim_average_pair_distances(nets):
    a, b = _uint8_images(8, 5, size=24), _uint8_images(9, 5, size=24)
    expected = _torch_run(nets["distance"], a / 255.0, b / 255.0).mean()
    for metric in (lpips, dreamsim):
        result = metric(nets["distance_path"], a, b, batch_size=2)
        assert result.available and result.value == pytest.approx(expected, rel=1e-4)
        assert metric(nets["distance_path"], a, a).value == 0.0


def test_lpips_with_masks_compares_only_mask_pixels(nets):
    a = np.random.default_rng(10).random((3, 24, 24, 3))
    b = a.copy()
    b[:, :, 12:] = 0.9  # differs only outside the mask
    masks = np.zeros((3, 24, 24), bool)
    masks[:, :, :12] = True
    assert lpips(nets["distance_path"], a, b, masks).value == 0.0
    assert lpips(nets["distance_path"], a, b).value > 0.0


def test_missing_networks_are_reported_unavailable(tmp_path):
    a = _uint8_images(11, 2)
    for metric in (fid, cmmd, lpips, dreamsim):
        result = metric(None, a, a)
        assert result == NetworkMetric(
            metric.__name__,
            False,
            reason=f"no {metric.__name__} network configured: pass the path of a local ONNX file",
        )
        missing = metric(tmp_path / "absent.onnx", a, a).as_dict()
        assert missing == {
            "available": False,
            "reason": f"{metric.__name__} network {tmp_path / 'absent.onnx'} not found",
        }


def test_wrong_network_kind_raises_with_guidance(nets):
    a = _uint8_images(12, 2)
    with pytest.raises(ValueError, match="takes 1 inputs, this metric passes 2"):
        lpips(nets["features_path"], a, a)
    with pytest.raises(ValueError, match="takes 2 inputs, this metric passes 1"):
        fid(nets["distance_path"], a, a)
    with pytest.raises(ValueError, match="pairs: got 2 and 1 images"):
        dreamsim(nets["distance_path"], a, a[:1])
