"""tcref.net: VGG-16 layout against torchvision's names and shapes, outputs per level, errors.

torchvision cannot be installed beside torch 2.13 here, so its ``vgg16().features``
state dict is written out below by hand (configuration "D", Simonyan & Zisserman).
"""

import pytest
import torch

from tcref.net import VGG16_WIDTHS, FeatureSaliencyNet, count_parameters, vgg_features

# torchvision.models.vgg16().features.state_dict(): key -> shape (conv weights and biases).
TORCHVISION_VGG16_FEATURES = {}
for index, (out_c, in_c) in {0: (64, 3), 2: (64, 64), 5: (128, 64), 7: (128, 128), 10: (256, 128),
                             12: (256, 256), 14: (256, 256), 17: (512, 256), 19: (512, 512),
                             21: (512, 512), 24: (512, 512), 26: (512, 512), 28: (512, 512)}.items():
    TORCHVISION_VGG16_FEATURES[f"features.{index}.weight"] = (out_c, in_c, 3, 3)
    TORCHVISION_VGG16_FEATURES[f"features.{index}.bias"] = (out_c,)


def test_vgg16_layout_matches_torchvision_names_and_shapes():
    encoder = torch.nn.Module()
    encoder.features = vgg_features(VGG16_WIDTHS)
    shapes = {k: tuple(v.shape) for k, v in encoder.state_dict().items()}
    assert shapes == TORCHVISION_VGG16_FEATURES
    assert [type(m).__name__ for m in encoder.features].count("MaxPool2d") == 4  # 1/16 at conv5_3


def fake_torchvision_vgg16(path):
    """A state dict with torchvision's VGG-16 keys (features and classifier), random values."""
    g = torch.Generator().manual_seed(0)
    state = {k: torch.randn(s, generator=g) for k, s in TORCHVISION_VGG16_FEATURES.items()}
    state["classifier.0.weight"] = torch.zeros(4, 8)  # ignored (shape shrunk to keep the test light)
    torch.save(state, path)
    return state


def test_from_vgg16_loads_and_freezes_the_encoder(tmp_path):
    state = fake_torchvision_vgg16(tmp_path / "vgg16.pth")
    net = FeatureSaliencyNet.from_vgg16(tmp_path / "vgg16.pth")
    for key, value in net.encoder.state_dict().items():
        assert torch.equal(value, state[key])
    assert not any(p.requires_grad for p in net.encoder.parameters())
    assert all(p.requires_grad for p in net.decoder.parameters())
    net.train()
    assert not net.encoder.training and net.decoder.training
    features, saliency = net(torch.rand(1, 3, 32, 48))
    assert [f.shape[1] for f in features] == [16] * 4


def test_from_vgg16_rejects_other_files(tmp_path):
    torch.save({"features.0.weight": torch.zeros(8, 3, 3, 3)}, tmp_path / "small.pth")
    with pytest.raises(ValueError, match="not a torchvision VGG-16"):
        FeatureSaliencyNet.from_vgg16(tmp_path / "small.pth")
    with pytest.raises(FileNotFoundError):
        FeatureSaliencyNet.from_vgg16(tmp_path / "missing.pth")


def test_output_shapes_and_ranges_per_level():
    torch.manual_seed(0)
    net = FeatureSaliencyNet()
    features, saliency = net(torch.rand(2, 3, 96, 160))
    for level, (F, S) in enumerate(zip(features, saliency)):
        assert F.shape == (2, 16, 96 >> level, 160 >> level)
        assert S.shape == (2, 1, 96 >> level, 160 >> level)
        for x in (F, S):
            assert torch.isfinite(x).all() and x.min() >= 0 and x.max() <= 1
            assert x.std() > 1e-4  # not a constant map
    assert count_parameters(net) == count_parameters(net, trainable_only=True) < 1_000_000


@pytest.mark.parametrize("size", [(90, 160), (96, 150), (8, 16)])
def test_clear_error_for_sizes_it_cannot_take(size):
    with pytest.raises(ValueError, match="multiples of 16"):
        FeatureSaliencyNet()(torch.rand(1, 3, *size))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        FeatureSaliencyNet()(torch.rand(3, 96, 160))


def test_eval_mode_features_depend_on_the_image_alone():
    torch.manual_seed(0)
    net = FeatureSaliencyNet()
    images = torch.rand(3, 3, 32, 48)
    net.train()
    net(images)  # one step of running statistics
    net.eval()
    alone = net(images[:1])[0][0]
    together = net(images)[0][0][:1]
    assert torch.allclose(alone, together, atol=1e-6)


def test_save_and_load_roundtrip(tmp_path):
    from tcref.net import CHECKPOINT_KIND
    torch.manual_seed(0)
    net = FeatureSaliencyNet(widths=(4, 4, 8, 8, 8))
    torch.save({"kind": CHECKPOINT_KIND, "config": net.config, "model": net.state_dict()}, tmp_path / "n.pt")
    loaded = FeatureSaliencyNet.load(tmp_path / "n.pt")
    image = torch.rand(1, 3, 32, 32)
    assert torch.equal(loaded(image)[1][0], net.eval()(image)[1][0])
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a tcref network checkpoint"):
        FeatureSaliencyNet.load(tmp_path / "other.pt")
