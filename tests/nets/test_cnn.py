"""Convolutional encoders: conv arithmetic, channels-last images, uint8 scaling, shape errors."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from kerb.nets.cnn import Conv1dEncoder, ImageCNN, conv_out_length, fit_conv1d_kernels


def test_conv_out_length() -> None:
    assert conv_out_length(19, 5, 2) == 8  # (19 - 5) // 2 + 1
    assert conv_out_length(8, 3, 1) == 6
    assert conv_out_length(36, 5, 2) == 16
    assert conv_out_length(4, 5, 1) == 0


def test_conv1d_over_the_rangefinders() -> None:
    torch.manual_seed(0)
    enc = Conv1dEncoder(1, 19)
    # 19 -> (19 - 5) // 2 + 1 = 8 -> 8 - 3 + 1 = 6 cells, 32 channels.
    assert enc.map_shape == (32, 6) and enc.out_dim == 192
    x = torch.rand(4, 19)
    assert enc.feature_map(x).shape == (4, 32, 6)
    flat = enc(x)
    assert flat.shape == (4, 192)
    torch.testing.assert_close(flat, enc(x.unsqueeze(1)), rtol=0, atol=0)
    torch.testing.assert_close(flat, enc.feature_map(x).flatten(1), rtol=0, atol=0)


def test_conv1d_multichannel_and_custom_layers() -> None:
    torch.manual_seed(1)
    enc = Conv1dEncoder(2, 10, channels=(4, 6), kernels=(3, 2), strides=(1, 2), activation="tanh")
    # 10 -> 8 -> (8 - 2) // 2 + 1 = 4.
    assert enc.map_shape == (6, 4) and enc.out_dim == 24
    assert enc(torch.rand(3, 2, 10)).shape == (3, 24)


def test_conv1d_computes_a_known_convolution() -> None:
    enc = Conv1dEncoder(1, 5, channels=(1,), kernels=(2,), strides=(1,))
    conv = enc.net[0]
    assert isinstance(conv, nn.Conv1d)
    with torch.no_grad():
        conv.weight.copy_(torch.tensor([[[1.0, -1.0]]]))
        conv.bias.fill_(0.5)
    out = enc(torch.tensor([[1.0, 4.0, 2.0, 2.0, 0.0]]))
    # relu(x[i] - x[i + 1] + 0.5) = relu(-2.5, 2.5, 0.5, 2.5).
    torch.testing.assert_close(out, torch.tensor([[0.0, 2.5, 0.5, 2.5]]))


def test_conv1d_errors_name_expected_and_got() -> None:
    with pytest.raises(ValueError, match=r"needs at least 5 cells, got 4"):
        Conv1dEncoder(1, 4)
    with pytest.raises(ValueError, match="one entry per layer"):
        Conv1dEncoder(1, 19, channels=(16,), kernels=(5, 3), strides=(2, 1))
    with pytest.raises(ValueError, match="positive"):
        Conv1dEncoder(1, 19, strides=(0, 1))
    enc = Conv1dEncoder(1, 19)
    with pytest.raises(ValueError, match=r"expects \(B, 19\) or \(B, 1, 19\), got \(4, 18\)"):
        enc(torch.rand(4, 18))
    with pytest.raises(ValueError, match=r"expects \(B, 2, 10\), got \(3, 10\)"):
        Conv1dEncoder(2, 10, kernels=(3, 3))(torch.rand(3, 10))


def test_fit_conv1d_kernels_reads_every_cell() -> None:
    assert fit_conv1d_kernels(19, (5, 3), (2, 1)) == (5, 3)  # 14 % 2 == 0 already
    assert fit_conv1d_kernels(36, (5, 3), (2, 1)) == (6, 3)  # windows 0..5, ..., 30..35
    assert fit_conv1d_kernels(5, (5, 3), (2, 1)) == (5, 1)  # 1 cell left for layer 2
    assert fit_conv1d_kernels(1, (5, 3), (2, 1)) == (1, 1)
    assert fit_conv1d_kernels(10, (3,), (3,)) == (4,)  # windows 0..3, 3..6, 6..9
    with pytest.raises(ValueError, match="one positive stride per kernel"):
        fit_conv1d_kernels(10, (3, 3), (1,))


def test_fitted_kernels_give_every_cell_a_gradient() -> None:
    torch.manual_seed(2)
    enc = Conv1dEncoder(1, 36, kernels=fit_conv1d_kernels(36, (5, 3), (2, 1)))
    x = torch.rand(16, 36, requires_grad=True)
    enc(x).sum().backward()
    assert x.grad is not None and bool(torch.all(x.grad.abs().sum(0) > 0))
    unfitted = Conv1dEncoder(1, 36)
    y = torch.rand(16, 36, requires_grad=True)
    unfitted(y).sum().backward()
    assert y.grad is not None and float(y.grad[:, 35].abs().sum()) == 0.0  # last cell unread


def test_image_cnn_shapes() -> None:
    torch.manual_seed(3)
    cnn = ImageCNN((84, 84, 3))
    # 84 -> (84 - 8) // 4 + 1 = 20 -> (20 - 4) // 2 + 1 = 9 -> 9 - 3 + 1 = 7.
    assert cnn.map_shape == (32, 7, 7) and cnn.out_dim == 32 * 7 * 7
    img = torch.randint(0, 256, (2, 84, 84, 3), dtype=torch.uint8)
    assert cnn.feature_map(img).shape == (2, 32, 7, 7)
    assert cnn(img).shape == (2, 1568)
    wide = ImageCNN((64, 48, 1))
    # H: 64 -> 15 -> 6 -> 4, W: 48 -> 11 -> 4 -> 2.
    assert wide.map_shape == (32, 4, 2) and wide.out_dim == 256
    assert wide(torch.rand(5, 64, 48, 1)).shape == (5, 256)


def test_image_cnn_uint8_equals_float_over_255() -> None:
    torch.manual_seed(4)
    cnn = ImageCNN((40, 40, 3))
    img = torch.randint(0, 256, (3, 40, 40, 3), dtype=torch.uint8)
    torch.testing.assert_close(cnn(img), cnn(img.float() / 255.0), rtol=0, atol=1e-6)
    assert not torch.allclose(cnn(img), cnn(img.float()))  # floats are not rescaled


def test_image_cnn_reads_channels_last() -> None:
    cnn = ImageCNN((3, 2, 3), channels=(1,), kernels=(1,), strides=(1,))
    conv = cnn.net[0]
    assert isinstance(conv, nn.Conv2d)
    with torch.no_grad():
        conv.weight.copy_(torch.tensor([0.0, 0.0, 1.0]).reshape(1, 3, 1, 1))
        conv.bias.zero_()
    img = torch.arange(18, dtype=torch.uint8).reshape(1, 3, 2, 3)
    expected = (img[..., 2].float() / 255.0).unsqueeze(1)  # (1, 1, 3, 2): the blue channel
    torch.testing.assert_close(cnn.feature_map(img), expected)


def test_image_cnn_errors() -> None:
    with pytest.raises(ValueError, match=r"image 10x10 too small: conv layer 1 .* got 1x1"):
        ImageCNN((10, 10, 3))
    with pytest.raises(ValueError, match=r"positive \(H, W, C\)"):
        ImageCNN((84, 84))
    cnn = ImageCNN((40, 40, 3))
    with pytest.raises(ValueError, match=r"expects images \(B, 40, 40, 3\).*got \(2, 3, 40, 40\)"):
        cnn(torch.zeros(2, 3, 40, 40, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"got \(40, 40, 3\)"):
        cnn(torch.zeros(40, 40, 3, dtype=torch.uint8))
