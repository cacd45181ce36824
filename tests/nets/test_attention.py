"""Attention cores: DARQN's soft attention, RAM's retina and glimpse core, the core contract."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

from kerb.nets.attention import GlimpseCore, SoftAttention, SoftAttentionCore, glimpse


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    """Tiny nets: one intra-op thread."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _starts(steps: int, batch: int) -> torch.Tensor:
    """(T, B) bool with only the first step starting an episode."""
    starts = torch.zeros(steps, batch, dtype=torch.bool)
    starts[0] = True
    return starts


# --- SoftAttention ---------------------------------------------------------------------------


def test_soft_attention_weights_are_a_distribution_over_positions() -> None:
    torch.manual_seed(0)
    attn = SoftAttention(channels=5, hidden=7, attn_dim=6)
    z, a = attn(torch.randn(3, 5, 12), torch.randn(3, 7))
    assert z.shape == (3, 5) and a.shape == (3, 12)
    assert torch.allclose(a.sum(1), torch.ones(3))
    assert bool((a > 0).all())
    z4, a4 = attn(torch.randn(3, 5, 3, 4), torch.randn(3, 7))
    assert z4.shape == (3, 5) and a4.shape == (3, 12)


def test_soft_attention_context_is_a_weighted_sum_of_the_features() -> None:
    torch.manual_seed(1)
    attn = SoftAttention(channels=4, hidden=3)
    f, h = torch.randn(2, 4, 6), torch.randn(2, 3)
    z, a = attn(f, h)
    assert torch.allclose(z, (f * a.unsqueeze(1)).sum(-1), atol=1e-6)


def test_soft_attention_picks_the_position_its_scores_favour() -> None:
    attn = SoftAttention(channels=3, hidden=2, attn_dim=3)
    with torch.no_grad():
        attn.w_f.weight.copy_(torch.eye(3))
        attn.w_f.bias.zero_()
        attn.w_h.weight.zero_()
        attn.w.weight.fill_(100.0)
    f = torch.zeros(2, 3, 5)
    target = torch.tensor([10.0, 20.0, 30.0])
    f[0, :, 3] = target
    f[1, :, 1] = 2 * target
    z, a = attn(f, torch.randn(2, 2))
    assert a[0, 3].item() == pytest.approx(1.0) and a[1, 1].item() == pytest.approx(1.0)
    assert torch.allclose(z[0], target) and torch.allclose(z[1], 2 * target)


def test_soft_attention_is_conditioned_on_the_state() -> None:
    torch.manual_seed(2)
    attn = SoftAttention(channels=4, hidden=3)
    f = torch.randn(2, 4, 6)
    h = torch.randn(2, 3, requires_grad=True)
    z, a = attn(f, h)
    (z.square().sum() + a[:, 0].sum()).backward()
    assert attn.w_h.weight.grad is not None and attn.w_h.weight.grad.abs().sum() > 0
    assert h.grad is not None and h.grad.abs().sum() > 0
    _, a_other = attn(f, torch.randn(2, 3))
    assert not torch.allclose(a, a_other)


def test_soft_attention_rejects_wrong_channels() -> None:
    with pytest.raises(ValueError, match="channels"):
        SoftAttention(4, 3)(torch.randn(2, 5, 6), torch.randn(2, 3))
    with pytest.raises(ValueError, match="feature map"):
        SoftAttention(4, 3)(torch.randn(2, 4), torch.randn(2, 3))


# --- SoftAttentionCore -----------------------------------------------------------------------


def test_soft_attention_core_shapes_and_info() -> None:
    torch.manual_seed(3)
    core = SoftAttentionCore(channels=4, positions=6, hidden=8)
    assert core.out_dim == 8 and core.state_size == 16
    state = core.initial_state(3)
    assert state.shape == (3, 16) and not bool(state.any())
    y, final, info = core(torch.randn(5, 3, 4, 2, 3), state, _starts(5, 3))
    assert y.shape == (5, 3, 8) and final.shape == (3, 16)
    assert info["states"].shape == (5, 3, 16) and info["attention"].shape == (5, 3, 6)
    assert torch.allclose(info["attention"].sum(-1), torch.ones(5, 3))
    assert torch.equal(info["states"][-1], final)
    assert torch.equal(y, info["states"][..., :8])
    with pytest.raises(ValueError, match="maps"):
        core(torch.randn(5, 3, 4, 7), state, _starts(5, 3))


def test_soft_attention_core_resets_the_state_at_episode_starts() -> None:
    torch.manual_seed(4)
    core = SoftAttentionCore(channels=4, positions=6, hidden=8)
    x = torch.randn(6, 3, 4, 6)
    starts = _starts(6, 3)
    starts[3, 1] = True
    y, _, _ = core(x, torch.randn(3, 16), starts)
    fresh, _, _ = core(x[3:, 1:2], core.initial_state(1), _starts(3, 1))
    assert torch.allclose(y[3:, 1], fresh[:, 0], atol=1e-6)
    assert not torch.allclose(y[3:, 0], fresh[:, 0], atol=1e-3)
    from_none, _, _ = core(x, None, starts)
    assert torch.allclose(from_none, y, atol=1e-6)


def test_soft_attention_core_carries_the_state_across_calls() -> None:
    torch.manual_seed(5)
    core = SoftAttentionCore(channels=4, positions=6, hidden=8)
    x = torch.randn(6, 2, 4, 6)
    y, final, _ = core(x, None, _starts(6, 2))
    y1, mid, _ = core(x[:2], None, _starts(2, 2))
    y2, end, _ = core(x[2:], mid, torch.zeros(4, 2, dtype=torch.bool))
    assert torch.allclose(torch.cat([y1, y2]), y, atol=1e-6)
    assert torch.allclose(end, final, atol=1e-6)


# --- glimpse ---------------------------------------------------------------------------------


def test_glimpse_at_the_centre_reads_the_central_pixels() -> None:
    image = torch.arange(16 * 16, dtype=torch.float32).reshape(1, 1, 16, 16)
    out = glimpse(image, torch.zeros(1, 2), patch=4, scales=1)
    assert out.shape == (1, 1, 4, 4)
    assert torch.allclose(out[0, 0], image[0, 0, 6:10, 6:10])


def test_glimpse_at_corners_pads_with_zeros_and_follows_x_y() -> None:
    height, width = 12, 16
    rows = torch.arange(height, dtype=torch.float32).unsqueeze(1)
    cols = torch.arange(width, dtype=torch.float32).unsqueeze(0)
    image = (1.0 + cols + 100.0 * rows).reshape(1, 1, height, width)
    loc = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0]])
    out = glimpse(image.expand(3, -1, -1, -1), loc, patch=4, scales=1)[:, 0]
    top_left, top_right, bottom_right = out
    assert torch.allclose(top_left[2:, 2:], image[0, 0, :2, :2])
    assert torch.allclose(top_right[2:, :2], image[0, 0, :2, -2:])
    assert torch.allclose(bottom_right[:2, :2], image[0, 0, -2:, -2:])
    for patch, inside in zip(out, ((2, 2), (2, 0), (0, 0)), strict=True):
        outside = torch.ones(4, 4, dtype=torch.bool)
        outside[inside[0] : inside[0] + 2, inside[1] : inside[1] + 2] = False
        assert bool((patch[outside] == 0).all())


def test_glimpse_moves_one_pixel_per_two_over_the_width() -> None:
    image = torch.arange(10 * 16, dtype=torch.float32).reshape(1, 1, 10, 16)
    loc = torch.tensor([[2.0 / 16, -2.0 / 10]])
    out = glimpse(image, loc, patch=4, scales=1)
    assert torch.allclose(out[0, 0], image[0, 0, 2:6, 7:11], atol=1e-4)


def test_glimpse_scales_cover_two_and_four_times_the_side() -> None:
    size, patch = 32, 4
    images = torch.eye(size * size).reshape(size * size, 1, size, size)
    out = glimpse(images, torch.zeros(size * size, 2), patch=patch, scales=3)
    assert out.shape == (size * size, 3, patch, patch)
    for k, (low, high) in enumerate(((14, 18), (12, 20), (8, 24))):
        seen = out[:, k].flatten(1).amax(1).reshape(size, size)
        footprint = torch.zeros(size, size)
        footprint[low:high, low:high] = 1.0 / 4**k
        assert torch.allclose(seen, footprint, atol=1e-6), k
    pixel = torch.zeros(1, 1, size, size)
    pixel[0, 0, 21, 18] = 1.0
    coarse = glimpse(pixel, torch.zeros(1, 2), patch=patch, scales=3)[0, 2]
    expected = torch.zeros(patch, patch)
    expected[(21 - 8) // 4, (18 - 8) // 4] = 1.0 / 16
    assert torch.allclose(coarse, expected, atol=1e-6)


def test_glimpse_cells_are_block_means_of_the_pixels_under_them() -> None:
    torch.manual_seed(3)
    images = torch.rand(2, 3, 64, 64)
    centres = ((20, 36), (44, 28))  # (x, y) in pixels: on the grid, patches inside the image
    loc = torch.tensor([[2 * x / 64 - 1, 2 * y / 64 - 1] for x, y in centres])
    out = glimpse(images, loc, patch=8, scales=3)
    for b, (x, y) in enumerate(centres):
        for k in range(3):
            half = 4 * 2**k
            crop = images[b : b + 1, :, y - half : y + half, x - half : x + half]
            expected = torch.nn.functional.avg_pool2d(crop, 2**k)[0]
            assert torch.allclose(out[b, 3 * k : 3 * k + 3], expected, atol=1e-6), (b, k)


def test_glimpse_stacks_channels_per_scale() -> None:
    torch.manual_seed(6)
    images = torch.rand(2, 3, 20, 20)
    out = glimpse(images, torch.rand(2, 2) * 2 - 1, patch=5, scales=2)
    assert out.shape == (2, 6, 5, 5)
    ones = glimpse(torch.ones(1, 2, 40, 40), torch.zeros(1, 2), patch=5, scales=3)
    assert torch.allclose(ones, torch.ones(1, 6, 5, 5), atol=1e-6)
    with pytest.raises(ValueError, match="loc"):
        glimpse(images, torch.zeros(2, 3), patch=5, scales=2)


# --- GlimpseCore -----------------------------------------------------------------------------


def _images(steps: int, batch: int, size: int = 32, seed: int = 0) -> torch.Tensor:
    """Random uint8 images (T, B, size, size, 3)."""
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (steps, batch, size, size, 3), dtype=torch.uint8, generator=gen)


def _core(**kwargs: object) -> GlimpseCore:
    defaults: dict[str, object] = dict(
        image_shape=(32, 32, 3), patch=4, scales=2, glimpse_dim=16, hidden=12
    )
    defaults.update(kwargs)
    return GlimpseCore(**defaults)  # type: ignore[arg-type]


def test_glimpse_core_shapes_and_info() -> None:
    torch.manual_seed(7)
    core = _core()
    assert core.out_dim == 12 and core.state_size == 26
    y, state, info = core(_images(5, 3), core.initial_state(3), _starts(5, 3))
    assert y.shape == (5, 3, 12) and state.shape == (3, 26)
    assert info["states"].shape == (5, 3, 26)
    assert info["location"].shape == info["next_location"].shape == (5, 3, 2)
    assert info["log_prob"].shape == info["baseline"].shape == (5, 3)
    assert torch.equal(info["location"][0], torch.zeros(3, 2))
    assert torch.equal(info["location"][1:], info["next_location"][:-1])
    assert torch.equal(state[:, -2:], info["next_location"][-1])
    assert bool((info["next_location"].abs() <= 1).all())
    with pytest.raises(ValueError, match="images"):
        core(_images(5, 3, size=16), None, _starts(5, 3))


def test_glimpse_core_samples_around_mu_with_its_log_prob() -> None:
    core = _core(loc_std=0.2)
    torch.manual_seed(8)
    _, _, info = core(_images(4, 2), None, _starts(4, 2))
    torch.manual_seed(8)
    _, _, again = core(_images(4, 2), None, _starts(4, 2))
    assert torch.equal(info["next_location"], again["next_location"])
    h = info["states"][..., :12]
    mu = torch.tanh(core.location(h))
    assert not torch.allclose(info["next_location"], mu, atol=1e-3)
    inside = (info["next_location"].abs() < 1).all(-1)
    normal = torch.distributions.Normal(mu, 0.2)
    expected = normal.log_prob(info["next_location"]).sum(-1)
    assert torch.allclose(info["log_prob"][inside], expected[inside], atol=1e-5)


def test_glimpse_core_generator_makes_sampling_reproducible() -> None:
    core = _core(generator=torch.Generator().manual_seed(3))
    _, _, first = core(_images(3, 2), None, _starts(3, 2))
    core.generator = torch.Generator().manual_seed(3)
    torch.manual_seed(123)
    _, _, second = core(_images(3, 2), None, _starts(3, 2))
    assert torch.equal(first["next_location"], second["next_location"])


def test_glimpse_core_deterministic_mode_follows_mu() -> None:
    torch.manual_seed(9)
    core = _core().set_stochastic(False)
    assert core.stochastic is False
    _, _, info = core(_images(4, 2), None, _starts(4, 2))
    mu = torch.tanh(core.location(info["states"][..., :12]))
    assert torch.allclose(info["next_location"], mu, atol=1e-6)
    constant = -2 * torch.log(torch.tensor(0.15 * (2 * torch.pi) ** 0.5))
    assert torch.allclose(info["log_prob"], constant.expand(4, 2), atol=1e-5)
    _, _, again = core(_images(4, 2), None, _starts(4, 2))
    assert torch.equal(info["next_location"], again["next_location"])


def test_glimpse_core_main_loss_skips_the_location_network_and_baseline() -> None:
    torch.manual_seed(10)
    core = _core()
    y, _, info = core(_images(4, 2), None, _starts(4, 2))
    y.sum().backward()
    for param in (*core.location.parameters(), *core.baseline.parameters()):
        assert param.grad is None or not bool(param.grad.any())
    for param in (core.conv.weight, core.what.weight, core.where.weight, core.cell.weight_ih):
        assert param.grad is not None and param.grad.abs().sum() > 0
    core.zero_grad()
    (info["log_prob"].sum() + info["baseline"].sum()).backward()
    for param in (core.location.weight, core.baseline.weight):
        assert param.grad is not None and param.grad.abs().sum() > 0
    for param in (core.conv.weight, core.what.weight, core.cell.weight_ih):
        assert param.grad is None or not bool(param.grad.any())


def test_a_backprop_location_takes_the_main_loss_through_the_bilinear_retina() -> None:
    """``backprop_location``: the main loss reaches the location network, and its gradient is
    the loss's true derivative through the bilinear sampling (central differences in float64,
    deterministic locations: the loss is piecewise smooth in them)."""
    torch.manual_seed(12)
    core = _core(backprop_location=True).double().set_stochastic(False)
    images = _images(4, 2).double() / 255.0

    def loss() -> torch.Tensor:
        y, _, _ = core(images, core.initial_state(2).double(), _starts(4, 2))
        return (y**2).sum()

    loss().backward()
    grad = core.location.bias.grad.clone()
    assert float(grad.abs().sum()) > 0 and core.baseline.weight.grad is None
    eps = 1e-6
    for i in range(2):
        with torch.no_grad():
            core.location.bias[i] += eps
            up = float(loss())
            core.location.bias[i] -= 2 * eps
            down = float(loss())
            core.location.bias[i] += eps
        assert abs((up - down) / (2 * eps) - float(grad[i])) < 1e-5 * max(1.0, abs(float(grad[i])))
    stochastic = _core(backprop_location=True).set_stochastic(True)
    y, _, _ = stochastic(_images(4, 2), None, _starts(4, 2))
    y.sum().backward()
    assert float(stochastic.location.weight.grad.abs().sum()) > 0


def test_glimpse_core_never_sees_pixels_outside_its_patches() -> None:
    torch.manual_seed(11)
    core = _core(image_shape=(64, 64, 3), patch=8, scales=3).set_stochastic(False)
    with torch.no_grad():
        core.location.weight.zero_()
        core.location.bias.zero_()
    images = _images(3, 2, size=64, seed=1)
    y, _, info = core(images, None, _starts(3, 2))
    assert not bool(info["location"].any())
    changed = images.clone()
    border = torch.ones(64, 64, dtype=torch.bool)
    border[12:52, 12:52] = False
    changed[:, :, border] = 255 - changed[:, :, border]
    y_changed, _, _ = core(changed, None, _starts(3, 2))
    assert torch.equal(y, y_changed)
    changed[:, :, 30, 30] = 255 - changed[:, :, 30, 30]
    y_centre, _, _ = core(changed, None, _starts(3, 2))
    assert not torch.allclose(y, y_centre)


def test_glimpse_core_reads_uint8_and_float_images_alike() -> None:
    torch.manual_seed(12)
    core = _core().set_stochastic(False)
    images = _images(2, 2)
    y_uint8, _, _ = core(images, None, _starts(2, 2))
    y_float, _, _ = core(images.float() / 255.0, None, _starts(2, 2))
    assert torch.allclose(y_uint8, y_float, atol=1e-6)


def test_glimpse_core_resets_the_state_at_episode_starts() -> None:
    torch.manual_seed(13)
    core = _core().set_stochastic(False)
    images = _images(6, 3, seed=2)
    starts = _starts(6, 3)
    starts[2, 2] = True
    y, _, info = core(images, torch.rand(3, 26) * 2 - 1, starts)
    assert torch.equal(info["location"][2, 2], torch.zeros(2))
    fresh, _, fresh_info = core(images[2:, 2:3], core.initial_state(1), _starts(4, 1))
    assert torch.allclose(y[2:, 2], fresh[:, 0], atol=1e-6)
    assert torch.allclose(info["next_location"][2:, 2], fresh_info["next_location"][:, 0])
    assert not torch.allclose(y[2:, 1], fresh[:, 0], atol=1e-3)


def test_glimpse_core_starts_each_episode_at_its_start_location() -> None:
    torch.manual_seed(12)
    core = _core(image_shape=(32, 32, 3), start=(0.25, 0.5)).set_stochastic(False)
    with torch.no_grad():
        core.location.weight.zero_()
    starts = _starts(4, 2)
    starts[2, 1] = True
    _, state, info = core(_images(4, 2, seed=3), None, starts)
    expected = torch.tensor([0.25, 0.5]).expand(4, 2, 2)
    # The untrained location network keeps looking at the start (its bias starts there), and
    # the state holds the offset from it: the zero state is an episode's first glimpse.
    assert torch.allclose(info["location"], expected, atol=1e-6)
    assert torch.allclose(info["next_location"], expected, atol=1e-6)
    assert torch.allclose(state[:, -2:], torch.zeros(2, 2), atol=1e-6)
    with pytest.raises(ValueError, match="start"):
        _core(start=(0.0, 1.0))


def test_glimpse_core_dashboard_reads_only_the_bottom_rows_as_column_means() -> None:
    torch.manual_seed(14)
    core = _core(image_shape=(64, 64, 3), patch=8, scales=3, dashboard=6).set_stochastic(False)
    with torch.no_grad():
        core.location.weight.zero_()
        core.location.bias.zero_()
    images = _images(3, 2, size=64, seed=4)
    y, _, _ = core(images, None, _starts(3, 2))
    # Outside the centred patches (the coarsest spans rows and columns 16..47) only the bottom
    # 6 rows are read: the pixels above them change nothing, ...
    changed = images.clone()
    changed[:, :, :12] = 255 - changed[:, :, :12]
    changed[:, :, 12:58, :12] = 255 - changed[:, :, 12:58, :12]
    y_changed, _, _ = core(changed, None, _starts(3, 2))
    assert torch.equal(y, y_changed)
    # ... a pixel of the bar in a column no patch covers does.
    changed[:, :, 62, 1] = 255 - changed[:, :, 62, 1]
    y_bar, _, _ = core(changed, None, _starts(3, 2))
    assert not torch.allclose(y, y_bar)
    # W_d sees one value per column: the mean of the 6 rows x 3 channels, in [0, 1].
    bar = torch.zeros(1, 1, 64, 64, 3, dtype=torch.uint8)
    bar[..., -6:, :16, :] = 255
    bar[..., -3:, 16:32, 0] = 255
    seen = {}
    core.dashboard.register_forward_hook(lambda _m, args, _o: seen.update(x=args[0]))
    core(bar, None, _starts(1, 1))
    expected = torch.zeros(1, 64)
    expected[0, :16] = 1.0
    expected[0, 16:32] = 3 / 18
    assert torch.allclose(seen["x"], expected, atol=1e-6)
    with pytest.raises(ValueError, match="dashboard"):
        _core(image_shape=(16, 16, 3), dashboard=17)
