from __future__ import annotations

import pytest
import torch

from tmsp.config import VARIANTS, ModelConfig, TrainConfig
from tmsp.model import TMSPModel


def fake_batch(b=3, r=64, channels=8, text_len=9):
    g = torch.Generator().manual_seed(0)
    return dict(
        img_global=torch.randn(b, 1280, generator=g),
        img_high=torch.randn(b, 1280, 4, 4, generator=g),
        img_mid=torch.randn(b, 112, 8, 8, generator=g),
        img_fine=torch.randn(b, 40, 16, 16, generator=g),
        img_rgb=torch.rand(b, 3, 32, 32, generator=g),
        text=torch.randn(b, text_len, 384, generator=g),
        text_mask=torch.arange(text_len)[None].repeat(b, 1) < torch.tensor([[9], [5], [2]])[:b],
        traj=torch.randn(b, r, channels, generator=g),
        traj_len=torch.tensor([40, 12, 80])[:b],
    )


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_gives_one_logit_per_sample(variant):
    cfg = ModelConfig.for_variant(variant)
    model = TMSPModel(cfg).eval()
    out = model(fake_batch(channels=cfg.traj_channels))
    assert out.shape == (3,) and torch.isfinite(out).all()


def test_inputs_that_are_off_are_not_read():
    model = TMSPModel(ModelConfig.for_variant("no_traj")).eval()
    batch = fake_batch()
    a = model(batch)
    batch["traj"] = batch["traj"] * 100
    assert torch.equal(a, model(batch))
    model = TMSPModel(ModelConfig.for_variant("full")).eval()
    assert not torch.equal(model(fake_batch()), model({**fake_batch(), "traj": fake_batch()["traj"] * 100}))


def test_padding_tokens_do_not_change_the_output():
    model = TMSPModel(ModelConfig()).eval()
    batch = fake_batch()
    a = model(batch)
    batch["text"] = batch["text"].clone()
    batch["text"][2, 2:] = 1000.0  # beyond sample 2's mask
    assert torch.allclose(a, model(batch), atol=1e-5)


def test_gradients_reach_the_trajectory_encoder():
    model = TMSPModel(ModelConfig())
    model(fake_batch()).sum().backward()
    assert model.trajectory.conv[0].weight.grad.abs().sum() > 0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(d_model=65), "divisible"),
        (dict(traj_encoder="lstm"), "traj_encoder"),
        (dict(use_image=False, use_traj=False), "at least one"),
        (dict(mid_grid=5), "mid_grid"),
        (dict(traj_pool=100), "traj_pool"),
    ],
)
def test_config_errors_show_the_value(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ModelConfig(**kwargs)


def test_train_config_validation():
    with pytest.raises(ValueError, match="lr > 0"):
        TrainConfig(data="d", out="o", lr=0.0)
    with pytest.raises(ValueError, match="variant"):
        ModelConfig.for_variant("no_everything")


def test_glimpses_read_the_image_where_the_trajectory_projects():
    model = TMSPModel(ModelConfig.for_variant("traj_in_image")).eval()
    batch = fake_batch(channels=11)
    batch["traj"][..., 8:10] = 0.2  # every step projects near pixel (25, 25) of 128
    a = model(batch)
    far = {**batch, "img_rgb": batch["img_rgb"].clone()}
    far["img_rgb"][..., 24:, 24:] = 0.0  # a region the trajectory never looks at
    assert torch.allclose(a, model(far), atol=1e-6)
    near = {**batch, "img_rgb": batch["img_rgb"].clone()}
    near["img_rgb"][..., 5:8, 5:8] = 5.0
    assert not torch.allclose(a, model(near), atol=1e-4)
