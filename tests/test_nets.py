"""Encoders and heads: sizes, layouts, the phi bottleneck, Gaussian/tanh/categorical log-probs."""

from __future__ import annotations

import math

import pytest
import torch

from vision_mscp.agents.losses import scp_awr_loss
from vision_mscp.nets import (
    CategoricalPolicy,
    GaussianSCP,
    GoalConditionedValue,
    GoalRepresentation,
    ImpalaCNN,
    MixtureSCP,
    MLPEncoder,
    ProjectedEncoder,
    ResidualBlock,
    TanhGaussianPolicy,
    ValueEnsemble,
    frames_to_input,
    length_normalize,
    make_encoder,
    mixture_log_prob,
)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def test_impala_flatten_is_2048_for_64x64():
    for variant in ("impala", "impala_small"):
        enc = make_encoder((64, 64, 3), pixel_encoder=variant, proj_dim=0)
        assert enc.out_dim == 2048
        out = enc(torch.rand(2, 3, 64, 64))
        assert out.shape == (2, 2048)


@pytest.mark.parametrize("size", [(32, 32), (20, 20), (17, 24)])
def test_impala_out_dim_matches_forward_for_any_size(size):
    cnn = ImpalaCNN(6, size, (4, 8, 8), num_blocks=1)
    out = cnn(torch.rand(3, 6, *size))
    assert out.shape == (3, cnn.out_dim)
    assert cnn.out_dim == 8 * math.ceil(size[0] / 8) * math.ceil(size[1] / 8)


def test_input_pool_is_the_cnn_on_block_averaged_frames():
    pooled = ImpalaCNN(6, (64, 64), (4, 8, 8), num_blocks=1, input_pool=2)
    plain = ImpalaCNN(6, (32, 32), (4, 8, 8), num_blocks=1)
    plain.load_state_dict(pooled.state_dict())
    x = torch.rand(3, 6, 64, 64)
    blocks = x.reshape(3, 6, 32, 2, 32, 2).mean(dim=(3, 5))  # each output pixel: the mean of a 2x2 block
    torch.testing.assert_close(pooled(x), plain(blocks))
    assert pooled.out_dim == plain.out_dim == 8 * 4 * 4
    assert not torch.allclose(pooled(x), plain(x[:, :, ::2, ::2]))  # averaged, not subsampled
    with pytest.raises(ValueError, match="input_pool"):
        ImpalaCNN(3, (8, 8), input_pool=0)


def test_input_crop_is_the_cnn_on_the_central_pixels_then_pooled():
    cropped = ImpalaCNN(3, (64, 64), (4, 8, 8), num_blocks=1, input_crop=40, input_pool=2)
    plain = ImpalaCNN(3, (20, 20), (4, 8, 8), num_blocks=1)
    plain.load_state_dict(cropped.state_dict())
    x = torch.rand(2, 3, 64, 64)
    centre = x[:, :, 12:52, 12:52].reshape(2, 3, 20, 2, 20, 2).mean(dim=(3, 5))
    torch.testing.assert_close(cropped(x), plain(centre))
    assert cropped.out_dim == 8 * 3 * 3
    y = x.clone()
    y[:, :, :12] = 0.0  # the border does not reach the output
    y[:, :, :, 52:] = 1.0
    torch.testing.assert_close(cropped(y), cropped(x))
    with pytest.raises(ValueError, match="input_crop"):
        ImpalaCNN(3, (16, 16), input_crop=17)


def test_impala_variants_residual_block_counts():
    full = make_encoder((16, 16, 3), pixel_encoder="impala", proj_dim=0)
    small = make_encoder((16, 16, 3), pixel_encoder="impala_small", proj_dim=0)
    count = lambda m: sum(isinstance(x, ResidualBlock) for x in m.modules())  # noqa: E731
    assert count(full) == 6 and count(small) == 3
    channels = [m.out_channels for m in full.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size == (3, 3)]
    assert channels[0] == 16 and max(channels) == 32


def test_residual_block_computes_relu_conv_relu_conv_plus_skip():
    block = ResidualBlock(4)
    x = torch.randn(2, 4, 5, 5)
    expected = x + block.conv1(torch.relu(block.conv0(torch.relu(x))))
    torch.testing.assert_close(block(x), expected)


def test_channels_last_gives_same_output_and_gradients_as_default_layout():
    enc = make_encoder((16, 16, 3), num_inputs=2, pixel_encoder="impala_small", proj_dim=8)
    frames = torch.randint(0, 256, (4, 16, 16, 6), dtype=torch.uint8)
    x_default = frames_to_input(frames, channels_last=False)
    x_cl = frames_to_input(frames, channels_last=True)
    assert x_default.is_contiguous() and x_cl.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(x_default, x_cl)
    assert float(x_default.max()) <= 1.0 and float(x_default.min()) >= 0.0

    out_default = enc(x_default)
    g_default = torch.autograd.grad(out_default.sum(), list(enc.parameters()))
    enc.to(memory_format=torch.channels_last)
    out_cl = enc(x_cl)
    g_cl = torch.autograd.grad(out_cl.sum(), list(enc.parameters()))
    torch.testing.assert_close(out_cl, out_default, rtol=1e-4, atol=1e-5)
    for a, b in zip(g_cl, g_default, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)


def test_frames_to_input_scales_uint8_and_moves_channels_first():
    frames = torch.zeros(1, 2, 3, 3, dtype=torch.uint8)
    frames[0, 1, 2, 0] = 255
    frames[0, 0, 0, 2] = 51
    x = frames_to_input(frames)
    assert x.shape == (1, 3, 2, 3)
    assert x[0, 0, 1, 2] == 1.0 and x[0, 2, 0, 0] == pytest.approx(0.2)
    assert float(x.sum()) == pytest.approx(1.2)


def test_mlp_encoder_identity_without_hidden_dims_and_layernorm_with():
    ident = MLPEncoder(5, ())
    x = torch.randn(3, 5)
    torch.testing.assert_close(ident(x), x)
    enc = MLPEncoder(5, (16, 16))
    y = enc(x)
    assert enc.out_dim == 16
    torch.testing.assert_close(y.mean(-1), torch.zeros(3), atol=1e-5, rtol=0)  # LayerNorm output


class PatternTrunk(torch.nn.Module):
    """A trunk whose features are one large input-independent pattern plus a small part that varies with x[:, 0]."""

    def __init__(self, dim: int = 64, scale: float = 100.0):
        super().__init__()
        self.out_dim = dim
        self.register_buffer("pattern", scale * torch.rand(dim))
        self.register_buffer("direction", torch.randn(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pattern + x[:, :1] * self.direction


def test_batch_norm_keeps_what_varies_between_inputs_that_a_large_pattern_hides_from_layer_norm():
    """network.scp_batch_norm: the pattern that made planners predict one latent everywhere is subtracted."""
    x = torch.randn(128, 3)
    plain, normed = ProjectedEncoder(PatternTrunk(), 32), ProjectedEncoder(PatternTrunk(), 32, batch_norm=True)
    normed.trunk.load_state_dict(plain.trunk.state_dict())
    assert [type(m).__name__ for m in normed.proj] == ["Linear", "BatchNorm1d", "GELU", "LayerNorm"]
    assert [type(m).__name__ for m in plain.proj] == ["Linear", "GELU", "LayerNorm"]
    spread_plain = plain(x).std(dim=0).mean().item()
    spread_normed = normed(x).std(dim=0).mean().item()
    assert spread_plain < 0.05 < 0.5 < spread_normed
    normed.eval()  # acting: running statistics, one input at a time
    one = normed(x[:1])
    assert one.shape == (1, 32) and torch.isfinite(one).all()
    torch.testing.assert_close(normed(x[:2])[:1], one)  # no longer depends on the rest of the batch


def test_mlp_encoder_batch_norm_sits_before_each_gelu():
    enc = MLPEncoder(5, (16, 8), batch_norm=True)
    assert [type(m).__name__ for m in enc.net] == ["Linear", "BatchNorm1d", "GELU", "LayerNorm"] * 2
    assert enc(torch.randn(4, 5)).shape == (4, 8)
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in make_encoder((5,), mlp_dims=(16,)).modules())


@pytest.mark.parametrize("obs_shape", [(16, 16, 3), (7,)])
def test_goal_representation_has_length_sqrt_latent_dim(obs_shape):
    enc = make_encoder(obs_shape, num_inputs=2, pixel_encoder="impala_small", proj_dim=0, mlp_dims=(32,))
    phi = GoalRepresentation(enc, latent_dim=10)
    if len(obs_shape) == 3:
        x = frames_to_input(torch.randint(0, 256, (5, 16, 16, 6), dtype=torch.uint8))
    else:
        x = torch.randn(5, 14)
    z = phi(x)
    assert z.shape == (5, 10)
    torch.testing.assert_close(torch.linalg.vector_norm(z, dim=-1), torch.full((5,), math.sqrt(10)))


def test_length_normalize_keeps_direction():
    z = torch.tensor([[3.0, 4.0], [0.0, -2.0]])
    out = length_normalize(z)
    torch.testing.assert_close(out, torch.tensor([[0.6, 0.8], [0.0, -1.0]]) * math.sqrt(2))


def test_value_ensemble_heads_are_independent():
    ens = ValueEnsemble(6, (16, 16), num_heads=2)
    x = torch.randn(4, 6)
    out = ens(x)
    assert out.shape == (2, 4)
    assert not torch.allclose(out[0], out[1])  # independently initialised
    out[0].sum().backward()
    assert all(p.grad is not None and p.grad.any() for p in ens.heads[0].parameters())
    assert all(p.grad is None or not p.grad.any() for p in ens.heads[1].parameters())


def test_goal_conditioned_value_sees_state_and_goal():
    state_enc = MLPEncoder(3, ())
    phi = GoalRepresentation(MLPEncoder(6, (8,)), latent_dim=4)
    v = GoalConditionedValue(state_enc, phi, ValueEnsemble(3 + 4, (16,), 2))
    s, g = torch.randn(2, 3), torch.randn(2, 3)
    out = v(s, torch.cat([g, s], -1))
    expected = v.ensemble(torch.cat([s, phi(torch.cat([g, s], -1))], -1))
    torch.testing.assert_close(out, expected)
    assert not torch.allclose(out, v(s, torch.cat([-g, s], -1)))


def test_gaussian_scp_log_prob_matches_torch_distribution_and_std_is_state_independent():
    head = GaussianSCP(5, latent_dim=3, hidden_dims=(8,))
    with torch.no_grad():
        head.log_std_param.copy_(torch.tensor([-1.0, 0.5, 1.0]))
    f = torch.randn(4, 5)
    target = torch.randn(4, 3)
    mean, log_std = head(f)
    ref = torch.distributions.Normal(mean, log_std.exp()).log_prob(target).sum(-1)
    torch.testing.assert_close(head.log_prob(f, target), ref)
    _, log_std2 = head(torch.randn(4, 5) * 10)
    torch.testing.assert_close(log_std, log_std2)


def test_gaussian_scp_log_std_is_clipped():
    head = GaussianSCP(2, latent_dim=2, hidden_dims=(4,), log_std_min=-5.0, log_std_max=2.0)
    with torch.no_grad():
        head.log_std_param.copy_(torch.tensor([-9.0, 7.0]))
    torch.testing.assert_close(head.log_std(), torch.tensor([-5.0, 2.0]))
    f = torch.randn(1, 2)
    torch.testing.assert_close(head.sample(f, 0.0), head(f)[0])
    assert not torch.allclose(head.sample(f, 1.0), head(f)[0])


def test_mixture_scp_log_prob_matches_torch_mixture_and_one_component_is_the_gaussian():
    head = MixtureSCP(5, latent_dim=3, hidden_dims=(8,), num_components=3)
    with torch.no_grad():
        head.log_std_param.copy_(torch.tensor([-1.0, 0.5, 1.0]))
    f, target = torch.randn(4, 5), torch.randn(4, 3)
    means, log_std, logits = head.components(f)
    assert means.shape == (4, 3, 3) and logits.shape == (4, 3)
    ref = torch.distributions.MixtureSameFamily(
        torch.distributions.Categorical(logits=logits),
        torch.distributions.Independent(torch.distributions.Normal(means, log_std.exp().expand_as(means)), 1))
    torch.testing.assert_close(head.log_prob(f, target), ref.log_prob(target))
    # acting reads the most probable component's mean
    mean, _ = head(f)
    torch.testing.assert_close(mean, means[torch.arange(4), logits.argmax(-1)])
    torch.testing.assert_close(head.sample(f, 0.0), mean)
    gauss = GaussianSCP(5, latent_dim=3, hidden_dims=(8,))
    m1, s1, l1 = gauss.components(f)
    torch.testing.assert_close(mixture_log_prob(m1, s1, l1, target), gauss.log_prob(f, target))
    with pytest.raises(ValueError, match="2 or more components"):
        MixtureSCP(5, num_components=1)


def test_mixture_scp_keeps_two_equally_good_routes_apart_where_the_gaussian_averages_them():
    """One input, two targets at opposite ends of the sphere, equal AWR weights: Eq. 6's Gaussian fit puts
    its mean near the middle (length near 0, so re-normalising points nowhere), the mixture's acting mean
    lands on one of the two."""
    d = 4
    a = torch.full((d,), 1.0)  # length sqrt(d) = 2, like phi's latents
    routes = torch.stack([a, -a])
    f = torch.ones(64, 3)
    targets = routes[torch.arange(64) % 2]
    adv = torch.zeros(64)
    fitted = {}
    for name, head in (("gaussian", GaussianSCP(3, d, (32,))), ("mixture", MixtureSCP(3, d, (32,), num_components=2))):
        opt = torch.optim.Adam(head.parameters(), lr=1e-2)
        for _ in range(400):
            means, log_std, logits = head.components(f)
            if name == "gaussian":
                loss, _ = scp_awr_loss(means[:, 0], log_std, targets, adv)
            else:
                loss, _ = scp_awr_loss(means, log_std, targets, adv, logits=logits)
            opt.zero_grad()
            loss.backward()
            opt.step()
        fitted[name] = head(f[:1])[0][0].detach()
    assert fitted["gaussian"].norm() < 0.3  # between the routes
    nearest = (routes - fitted["mixture"]).norm(dim=-1).min()
    assert nearest < 0.3, fitted["mixture"]  # on one route


def test_categorical_policy_log_prob_and_greedy_action():
    pol = CategoricalPolicy(4, num_actions=5, hidden_dims=(8,))
    f = torch.randn(6, 4)
    actions = torch.tensor([0, 1, 2, 3, 4, 0])
    logits = pol(f)
    torch.testing.assert_close(pol.log_prob(f, actions), torch.log_softmax(logits, -1)[torch.arange(6), actions])
    torch.testing.assert_close(pol.act(f), logits.argmax(-1))
    samples = pol.act(f, temperature=1.0)
    assert samples.shape == (6,) and int(samples.min()) >= 0 and int(samples.max()) < 5


@pytest.mark.parametrize("state_dependent_std", [False, True])
def test_tanh_gaussian_log_prob_matches_change_of_variables(state_dependent_std):
    pol = TanhGaussianPolicy(4, action_dim=2, hidden_dims=(8,), state_dependent_std=state_dependent_std)
    f = torch.randn(5, 4)
    a = torch.rand(5, 2) * 1.8 - 0.9
    mean, log_std = pol(f)
    base = torch.distributions.Normal(mean, log_std.exp())
    ref = torch.distributions.TransformedDistribution(base, [torch.distributions.TanhTransform()])
    torch.testing.assert_close(pol.log_prob(f, a), ref.log_prob(a).sum(-1), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(pol.act(f), torch.tanh(mean))
    sample = pol.act(f, temperature=1.0)
    assert bool((sample.abs() < 1).all())
    assert torch.isfinite(pol.log_prob(f, torch.ones(5, 2))).all()  # boundary actions are clipped
