"""World model shapes, conv depth per image size, initialisation and parameter count."""

from __future__ import annotations

import pytest
import torch

from modem.agent.world_model import ModelSizes, WorldModel, conv_layout, conv_output_size


@pytest.mark.parametrize(
    ("size", "layers", "out"), [(64, 4, 2), (84, 4, 3), (96, 4, 4), (128, 5, 2), (224, 6, 2)]
)
def test_conv_depth_follows_image_size(size, layers, out):
    assert len(conv_layout(size)) == layers and conv_output_size(size) == out


def test_too_small_images_fail_clearly():
    with pytest.raises(ValueError, match="too small"):
        conv_layout(16)


def test_parameter_count_at_224_is_the_papers():
    model = WorldModel(action_dim=4, image_channels=6, image_size=224, state_dim=8)
    assert 1.55e6 < model.parameter_count() < 1.65e6  # REFERENCE.md: about 1.6M


@pytest.mark.parametrize("size", [64, 84, 96, 128, 224])
@pytest.mark.parametrize("with_state", [True, False])
def test_shapes(size, with_state):
    model = WorldModel(
        action_dim=4, image_channels=6, image_size=size, state_dim=8 if with_state else None
    )
    rgb = torch.randint(0, 256, (3, 6, size, size), dtype=torch.uint8)
    state = torch.randn(3, 8) if with_state else None
    z = model.encode(rgb, state)
    a = torch.rand(3, 4) * 2 - 1
    nz, r = model.next(z, a)
    q1, q2 = model.q(z, a)
    assert z.shape == nz.shape == (3, 50) and r.shape == q1.shape == q2.shape == (3, 1)
    assert model.pi(z).shape == (3, 4) and model.pi(z).abs().max() <= 1


def test_state_only_variant_and_latent_size():
    model = WorldModel(
        action_dim=6, image_channels=None, image_size=None, state_dim=24,
        sizes=ModelSizes(latent_dim=100),
    )  # fmt: skip
    assert model.encoder.image is None and model.encoder.fuse is None
    assert model.encode(None, torch.randn(5, 24)).shape == (5, 100)
    with pytest.raises(ValueError, match="needs state"):
        model.encode(None, None)


def test_reward_and_q_start_at_zero_and_policy_noise_is_clipped():
    model = WorldModel(action_dim=4, image_channels=None, image_size=None, state_dim=8)
    z = torch.randn(64, 50)
    a = torch.rand(64, 4)
    assert torch.all(model.next(z, a)[1] == 0)
    assert all(torch.all(q == 0) for q in model.q(z, a))
    torch.manual_seed(0)
    noisy = model.pi(z, std=10.0)
    assert (noisy - model.pi(z)).abs().max() <= 0.3 + 1e-6 and noisy.abs().max() <= 1


def test_bf16_model_stays_close_to_fp32():
    torch.manual_seed(0)
    fp32 = WorldModel(action_dim=4, image_channels=6, image_size=64, state_dim=8)
    for module in fp32.modules():  # non-zero heads, so that their outputs can be compared
        if isinstance(module, torch.nn.Linear):
            torch.nn.init.normal_(module.weight, std=module.in_features**-0.5)
    bf16 = WorldModel(action_dim=4, image_channels=6, image_size=64, state_dim=8, bf16=True)
    bf16.load_state_dict(fp32.state_dict())
    rgb = torch.randint(0, 256, (16, 6, 64, 64), dtype=torch.uint8)
    state, a = torch.randn(16, 8), torch.rand(16, 4) * 2 - 1
    z32, z16 = fp32.encode(rgb, state), bf16.encode(rgb, state)
    outputs = [
        (z32, z16),
        *zip(fp32.next(z32, a), bf16.next(z32, a), strict=True),
        *zip(fp32.q(z32, a), bf16.q(z32, a), strict=True),
        (fp32.pi(z32), bf16.pi(z32)),
    ]
    for x32, x16 in outputs:  # output layers run in float32: values keep float32 dtype
        assert x16.dtype == torch.float32
        assert (x32 - x16).norm() / x32.norm() < 0.02


def test_in_place_relu_encoder_gives_the_values_and_gradients_of_an_out_of_place_one():
    """The conv stack's ReLUs act in place (a speed choice): exactly the same numbers."""
    torch.manual_seed(0)
    model = WorldModel(action_dim=4, image_channels=6, image_size=64, state_dim=8)
    plain = WorldModel(action_dim=4, image_channels=6, image_size=64, state_dim=8)
    plain.load_state_dict(model.state_dict())
    relus = [i for i, m in enumerate(plain.encoder.image) if isinstance(m, torch.nn.ReLU)]
    assert relus and all(model.encoder.image[i].inplace for i in relus)
    for i in relus:
        plain.encoder.image[i] = torch.nn.ReLU()
    rgb = torch.randint(0, 256, (8, 6, 64, 64), dtype=torch.uint8)
    state = torch.randn(8, 8)
    z, z_plain = model.encode(rgb, state), plain.encode(rgb, state)
    assert torch.equal(z, z_plain)
    z.square().sum().backward()
    z_plain.square().sum().backward()
    for p, q in zip(model.encoder.parameters(), plain.encoder.parameters(), strict=True):
        assert torch.equal(p.grad, q.grad)
