"""Diffusers backend with tiny randomly initialised models saved to disk and loaded back through
the backend (no weights, no network)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")
transformers = pytest.importorskip("transformers")

from stages.views.diffusers_backend import (  # noqa: E402
    CONDITIONING_SCALES,
    generate_sd_views,
    load_controlnet_pipeline,
)

SIZE = 16
BLOCKS = {"block_out_channels": (8, 16), "norm_num_groups": 4}
UNET_BLOCKS = {
    **BLOCKS,
    "layers_per_block": 1,
    "down_block_types": ("DownBlock2D", "CrossAttnDownBlock2D"),
    "cross_attention_dim": 16,
    "attention_head_dim": 2,
}


def _controlnet(seed: int):
    """A tiny ControlNet whose zero-initialised output convolutions are made random, so the
    control images change the result."""
    torch.manual_seed(seed)
    model = diffusers.ControlNetModel(
        in_channels=4, conditioning_embedding_out_channels=(4, 8), **UNET_BLOCKS
    )
    with torch.no_grad():
        for parameter in model.parameters():
            if not parameter.any():
                parameter.normal_(0.0, 0.3)
    return model


@pytest.fixture(scope="module")
def model_dirs(tmp_path_factory):
    """Tiny SD 1.5-shaped pipeline (VAE downsampling 2) and three ControlNets on disk."""
    root = tmp_path_factory.mktemp("tiny_sd")
    torch.manual_seed(0)
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in "abcdefghijklmnopqrstuvwxyz":
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    (root / "vocab.json").write_text(json.dumps(vocab))
    (root / "merges.txt").write_text("#version: 0.2\n")
    tokenizer = transformers.CLIPTokenizer(
        str(root / "vocab.json"), str(root / "merges.txt"), model_max_length=16
    )
    text_encoder = transformers.CLIPTextModel(
        transformers.CLIPTextConfig(
            vocab_size=len(vocab),
            hidden_size=16,
            intermediate_size=32,
            num_attention_heads=2,
            num_hidden_layers=1,
            max_position_embeddings=16,
            bos_token_id=0,
            eos_token_id=1,
            pad_token_id=1,
        )
    )
    unet = diffusers.UNet2DConditionModel(
        sample_size=SIZE // 2,
        in_channels=4,
        out_channels=4,
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        **UNET_BLOCKS,
    )
    vae = diffusers.AutoencoderKL(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 2,
        up_block_types=("UpDecoderBlock2D",) * 2,
        latent_channels=4,
        sample_size=SIZE,
        **BLOCKS,
    )
    scheduler = diffusers.DDIMScheduler(
        beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012, clip_sample=False
    )
    diffusers.StableDiffusionControlNetPipeline(
        vae=vae,
        text_encoder=text_encoder,
        tokenizer=tokenizer,
        unet=unet,
        controlnet=_controlnet(1),
        scheduler=scheduler,
        safety_checker=None,
        feature_extractor=None,
        requires_safety_checker=False,
    ).save_pretrained(root / "sd15")
    dirs = {"base_model": root / "sd15"}
    for i, name in enumerate(("normal", "depth", "canny")):
        dirs[f"{name}_controlnet"] = root / name
        _controlnet(10 + i).save_pretrained(root / name)
    return dirs


@pytest.fixture(scope="module")
def pipeline(model_dirs, monkeypatch_module):
    monkeypatch_module.setenv("HF_HUB_OFFLINE", "1")  # any download attempt would fail
    return load_controlnet_pipeline(**model_dirs)


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as mp:
        yield mp


@pytest.fixture(scope="module")
def controls():
    rng = np.random.default_rng(0)
    n = 3
    return {
        "normals": rng.random((n, SIZE, SIZE, 3)),
        "depth": rng.random((n, SIZE, SIZE)),
        "canny": (rng.random((n, SIZE, SIZE)) > 0.8).astype(np.float32),
    }


PROMPTS = ["a red cow", "a blue fish", "a green shell"]


def _generate(pipeline, controls, seed=0, **kwargs):
    return generate_sd_views(
        pipeline,
        PROMPTS,
        **controls,
        generator=torch.Generator().manual_seed(seed),
        steps=2,
        **kwargs,
    )


def test_loads_three_controlnets_in_order(pipeline):
    assert isinstance(pipeline.controlnet, diffusers.MultiControlNetModel)
    assert len(pipeline.controlnet.nets) == 3
    assert pipeline.safety_checker is None
    assert CONDITIONING_SCALES == (1.0, 0.7, 0.5)


def test_generates_seeded_linear_views_independent_of_batching(pipeline, controls):
    views = _generate(pipeline, controls, batch_size=2)
    assert views.shape == (3, SIZE, SIZE, 3) and views.dtype == np.float32
    assert views.min() >= 0.0 and views.max() <= 1.0 and views.std() > 0.01
    np.testing.assert_allclose(_generate(pipeline, controls, batch_size=3), views, atol=1e-4)
    assert np.abs(_generate(pipeline, controls, seed=1) - views).max() > 0.01


def test_control_images_steer_the_views_by_their_scales(pipeline, controls):
    other_canny = {**controls, "canny": 1.0 - controls["canny"]}
    base = _generate(pipeline, controls)
    assert np.abs(_generate(pipeline, other_canny) - base).max() > 1e-3
    no_canny = (1.0, 0.7, 0.0)
    np.testing.assert_allclose(
        _generate(pipeline, other_canny, conditioning_scales=no_canny),
        _generate(pipeline, controls, conditioning_scales=no_canny),
        atol=1e-5,
    )


def test_bad_inputs_are_refused(pipeline, controls, model_dirs, tmp_path):
    with pytest.raises(ValueError, match=r"depth must be \(n, H, W\) = \(3, 16, 16\)"):
        _generate(pipeline, {**controls, "depth": controls["depth"][:, :8]})
    with pytest.raises(ValueError, match="views must be multiples of 2 pixels, got 15x15"):
        _generate(
            pipeline,
            {k: v[:, :15, :15] for k, v in controls.items()},
        )
    with pytest.raises(FileNotFoundError, match=r"canny_controlnet=.*nothing is downloaded"):
        load_controlnet_pipeline(**{**model_dirs, "canny_controlnet": tmp_path / "absent"})


def test_missing_diffusers_gives_an_install_hint(monkeypatch, model_dirs):
    monkeypatch.setitem(sys.modules, "diffusers", None)
    with pytest.raises(ImportError, match=r"pip install 'gloss-pipeline\[sd\]'"):
        load_controlnet_pipeline(**model_dirs)
