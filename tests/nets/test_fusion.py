"""Sensor fusion: groups from presets, per-branch locality, every column used, image branch."""

from __future__ import annotations

import pytest
import torch

from kerb.nets.cnn import Conv1dEncoder
from kerb.nets.fusion import SensorFusion, SensorGroup, sensor_groups


def test_default_preset_groups() -> None:
    groups = sensor_groups("default")
    # angle(0), track(1..19), trackPos(20), speedX/Y/Z(21..23), wheelSpinVel(24..27), rpm(28).
    assert [(g.name, g.kind) for g in groups] == [("state", "mlp"), ("track", "conv1d")]
    assert groups[0].columns == (0, *range(20, 29))
    assert groups[1].columns == tuple(range(1, 20))


def test_traffic_paper_full_and_key_list_groups() -> None:
    traffic = {g.name: g for g in sensor_groups("traffic")}
    assert set(traffic) == {"state", "track", "opponents"}
    assert traffic["opponents"].columns == tuple(range(29, 65))
    assert traffic["opponents"].kind == "conv1d"
    paper = sensor_groups("paper")  # trackPos(0), track(1..19), speedX(20)
    assert [(g.name, g.columns) for g in paper] == [
        ("state", (0, 20)),
        ("track", tuple(range(1, 20))),
    ]
    full = {g.name: g for g in sensor_groups("full")}  # all 79 SCR columns in SCR order
    assert full["opponents"].columns == tuple(range(8, 44))
    assert full["track"].columns == tuple(range(49, 68))  # after racePos, rpm, speedX/Y/Z (44..48)
    assert full["focus"].columns == tuple(range(74, 79)) and full["focus"].kind == "conv1d"
    assert len(full["state"].columns) == 79 - 36 - 19 - 5
    only_track = sensor_groups(["track", "opponents"])
    assert [(g.name, g.columns[0], len(g.columns)) for g in only_track] == [
        ("track", 0, 19),
        ("opponents", 19, 36),
    ]
    with pytest.raises(ValueError, match="unknown observation preset"):
        sensor_groups("nope")


def test_sensor_group_validation() -> None:
    with pytest.raises(ValueError, match="unknown kind 'lstm'; choose one of conv1d, mlp"):
        SensorGroup("a", (0,), "lstm")
    with pytest.raises(ValueError, match="'a' has no columns"):
        SensorGroup("a", ())
    with pytest.raises(ValueError, match=r"repeats columns: \(1, 1\)"):
        SensorGroup("a", (1, 1))
    with pytest.raises(ValueError, match="without '.'"):
        SensorGroup("a.b", (0,))


def test_fusion_shapes_and_kernels_fitted_per_array() -> None:
    torch.manual_seed(0)
    net = SensorFusion(65, sensor_groups("traffic"), embed_dim=8, out_dim=12)
    assert net.out_dim == 12 and net.branch_names == ("state", "track", "opponents")
    x = torch.rand(5, 65)
    assert net(x).shape == (5, 12)
    assert net.embeddings(x).shape == (5, 3, 8)
    track, opponents = net.branches[1][0], net.branches[2][0]
    assert isinstance(track, Conv1dEncoder) and isinstance(opponents, Conv1dEncoder)
    assert track.map_shape == (32, 6)  # 19 -> 8 -> 6, kernels (5, 3)
    assert opponents.map_shape == (32, 14)  # 36 -> 16 -> 14, kernels fitted to (6, 3)
    focus = SensorFusion(79, sensor_groups("full"), embed_dim=8, out_dim=12)
    focus_enc = focus.branches[focus.branch_names.index("focus")][0]
    assert focus_enc.map_shape == (32, 1)  # 5 -> 1 -> 1, kernels (5, 1)
    assert focus(torch.rand(2, 79)).shape == (2, 12)


def test_every_column_gets_a_gradient() -> None:
    torch.manual_seed(1)
    for preset, size in (("default", 29), ("traffic", 65), ("full", 79)):
        net = SensorFusion(size, sensor_groups(preset), embed_dim=16, out_dim=32)
        x = torch.rand(32, size, requires_grad=True)
        net(x).sum().backward()
        assert x.grad is not None
        dead = torch.nonzero(x.grad.abs().sum(0) == 0).flatten().tolist()
        assert dead == [], f"{preset}: columns {dead} get no gradient"


def test_each_embedding_depends_only_on_its_own_columns() -> None:
    torch.manual_seed(2)
    groups = sensor_groups("traffic")
    net = SensorFusion(65, groups, embed_dim=8, out_dim=12)
    x = torch.rand(16, 65, requires_grad=True)
    emb = net.embeddings(x)
    for i, g in enumerate(groups):
        (grad,) = torch.autograd.grad(emb[:, i].sum(), x, retain_graph=True)
        reached = set(torch.nonzero(grad.abs().sum(0) > 0).flatten().tolist())
        assert reached == set(g.columns), g.name
    base = net.embeddings(x).detach()
    bumped = x.detach().clone()
    bumped[:, 1:20] += 0.5  # the track columns
    after = net.embeddings(bumped).detach()
    torch.testing.assert_close(after[:, 0], base[:, 0], rtol=0, atol=0)  # state unchanged
    torch.testing.assert_close(after[:, 2], base[:, 2], rtol=0, atol=0)  # opponents unchanged
    assert float((after[:, 1] - base[:, 1]).abs().max()) > 1e-4
    assert not torch.allclose(net(bumped), net(x))


def test_columns_in_no_group_are_ignored() -> None:
    torch.manual_seed(3)
    net = SensorFusion(31, sensor_groups("default"), embed_dim=8, out_dim=8)
    x = torch.rand(4, 31)
    y = x.clone()
    y[:, 29:] = 9.0
    torch.testing.assert_close(net(x), net(y), rtol=0, atol=0)


def test_group_errors_name_the_columns() -> None:
    with pytest.raises(ValueError, match=r"'track' has columns \[29, 30\] outside 0..28"):
        SensorFusion(29, [SensorGroup("track", tuple(range(12, 31)), "conv1d")])
    overlap = [SensorGroup("a", (0, 1, 2)), SensorGroup("b", (2, 3), "conv1d")]
    with pytest.raises(ValueError, match=r"'a' and 'b' overlap on columns \[2\]"):
        SensorFusion(4, overlap)
    with pytest.raises(ValueError, match="two sensor groups are named 'a'"):
        SensorFusion(4, [SensorGroup("a", (0,)), SensorGroup("a", (1,))])
    with pytest.raises(ValueError, match="at least one sensor group or an image_shape"):
        SensorFusion(4, [])
    with pytest.raises(ValueError, match="'image' is taken"):
        SensorFusion(4, [SensorGroup("image", (0,))], image_shape=(36, 36, 3))


def test_input_errors() -> None:
    net = SensorFusion(29, sensor_groups("default"))
    with pytest.raises(ValueError, match=r"expects sensors \(B, 29\), got \(4, 28\)"):
        net(torch.rand(4, 28))
    with pytest.raises(ValueError, match="built without image_shape"):
        net({"image": torch.zeros(4, 36, 36, 3), "sensors": torch.rand(4, 29)})
    with pytest.raises(ValueError, match=r"reads keys 'image' and 'sensors', got \['lidar'\]"):
        net({"lidar": torch.rand(4, 29)})
    torch.testing.assert_close(net({"sensors": torch.ones(2, 29)}), net(torch.ones(2, 29)))


def test_image_branch() -> None:
    torch.manual_seed(4)
    net = SensorFusion(
        29, sensor_groups("default"), embed_dim=8, out_dim=10, image_shape=(36, 36, 3)
    )
    assert net.branch_names == ("state", "track", "image")
    image = torch.randint(0, 256, (3, 36, 36, 3), dtype=torch.uint8)
    sensors = torch.rand(3, 29)
    out = net({"image": image, "sensors": sensors})
    assert out.shape == (3, 10)
    emb = net.embeddings({"image": image, "sensors": sensors})
    other = net.embeddings({"image": 255 - image, "sensors": sensors})
    torch.testing.assert_close(other[:, :2], emb[:, :2], rtol=0, atol=0)
    assert not torch.allclose(other[:, 2], emb[:, 2])
    with pytest.raises(ValueError, match="expects a dict with key 'image'"):
        net(sensors)
    with pytest.raises(ValueError, match="image batch 2 differs from sensors batch 3"):
        net({"image": image[:2], "sensors": sensors})
    image_only = SensorFusion(29, [], embed_dim=8, out_dim=10, image_shape=(36, 36, 3))
    assert image_only({"image": image}).shape == (3, 10)
