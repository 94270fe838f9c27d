"""ONNX de-lighting backend with tiny models built and saved as ONNX in the test."""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper  # noqa: E402

from stages.delighting.onnx_backend import OnnxDelighter  # noqa: E402
from stages.io.images import linear_to_srgb, srgb_to_linear  # noqa: E402


def _save(path, nodes, inputs, outputs, size=("h", "w")):
    """Save a graph whose inputs / outputs are (1, C, H, W) float tensors, named as given with
    their channel counts."""

    def info(name, channels):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, [1, channels, *size])

    graph = helper.make_graph(
        nodes,
        "tiny_delighter",
        [info(n, c) for n, c in inputs],
        [info(n, c) for n, c in outputs],
        initializer=[
            helper.make_tensor("half", TensorProto.FLOAT, [], [0.5]),
            helper.make_tensor("c0", TensorProto.INT64, [1], [0]),
            helper.make_tensor("c1", TensorProto.INT64, [1], [1]),
            helper.make_tensor("c2", TensorProto.INT64, [1], [2]),
            helper.make_tensor("c3", TensorProto.INT64, [1], [3]),
            helper.make_tensor("axis1", TensorProto.INT64, [1], [1]),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)
    return path


@pytest.fixture
def full_model(tmp_path):
    """albedo = rgb / 2, roughness = normals z, metallic = rgb red (all in the model's
    encoding)."""
    nodes = [
        helper.make_node("Mul", ["rgb", "half"], ["albedo"]),
        helper.make_node("Slice", ["normals", "c2", "c3", "axis1"], ["roughness"]),
        helper.make_node("Slice", ["rgb", "c0", "c1", "axis1"], ["metallic"]),
    ]
    return _save(
        tmp_path / "full.onnx",
        nodes,
        [("rgb", 3), ("normals", 3)],
        [("albedo", 3), ("roughness", 1), ("metallic", 1)],
    )


@pytest.fixture
def view():
    rng = np.random.default_rng(0)
    image = rng.uniform(0.0, 1.0, (16, 24, 3)).astype(np.float32)
    normals = rng.normal(size=(16, 24, 3))
    normals /= np.linalg.norm(normals, axis=2, keepdims=True)
    mask = np.zeros((16, 24), bool)
    mask[2:14, 3:20] = True
    return image, normals.astype(np.float32), mask


def test_full_contract_in_srgb(full_model, view):
    image, normals, mask = view
    delit = OnnxDelighter(full_model)(image, normals, mask)
    assert delit.valid and delit.albedo.shape == (16, 24, 3) and delit.albedo.dtype == np.float32
    expected = srgb_to_linear(0.5 * linear_to_srgb(image))
    np.testing.assert_allclose(delit.albedo[mask], expected[mask], atol=1e-5)
    np.testing.assert_allclose(
        delit.roughness[mask], np.clip(normals[..., 2], 0, 1)[mask], atol=1e-6
    )
    np.testing.assert_allclose(delit.metallic[mask], linear_to_srgb(image[..., 0])[mask], atol=1e-5)
    for values in (delit.albedo, delit.roughness, delit.metallic, delit.confidence):
        assert np.all(values[~mask] == 0)
    np.testing.assert_array_equal(delit.confidence, mask.astype(np.float32))
    assert delit.shading is None and delit.sh_coefficients is None


def test_rgb_only_model_in_linear_encoding(tmp_path, view):
    image, normals, mask = view
    path = _save(
        tmp_path / "identity.onnx",
        [helper.make_node("Identity", ["rgb"], ["albedo"])],
        [("rgb", 3)],
        [("albedo", 3)],
    )
    delit = OnnxDelighter(path, encoding="linear")(image, normals, mask)
    np.testing.assert_allclose(delit.albedo[mask], image[mask], atol=1e-7)
    assert delit.roughness is None and delit.metallic is None


def test_contract_violations_name_what_the_model_has(tmp_path, view):
    image, normals, mask = view
    bad_input = _save(
        tmp_path / "bad_in.onnx",
        [helper.make_node("Identity", ["image"], ["albedo"])],
        [("image", 3)],
        [("albedo", 3)],
    )
    with pytest.raises(ValueError, match=r"has inputs \['image'\]; the contract is 'rgb'"):
        OnnxDelighter(bad_input)
    bad_output = _save(
        tmp_path / "bad_out.onnx",
        [helper.make_node("Identity", ["rgb"], ["out"])],
        [("rgb", 3)],
        [("out", 3)],
    )
    with pytest.raises(ValueError, match=r"has outputs \['out'\]; the contract needs 'albedo'"):
        OnnxDelighter(bad_output)
    fixed = _save(
        tmp_path / "fixed.onnx",
        [helper.make_node("Identity", ["rgb"], ["albedo"])],
        [("rgb", 3)],
        [("albedo", 3)],
        size=(8, 8),
    )
    with pytest.raises(ValueError, match="fixed at 8x8, the view is 24x16"):
        OnnxDelighter(fixed)(image, normals, mask)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        OnnxDelighter(tmp_path / "absent.onnx")
