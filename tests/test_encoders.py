"""The image and language encoders every method shares."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy.errors import ConfigError, PolicyError
from policy.language import (
    EMBEDDING_DIM,
    EMBEDDING_MODEL,
    InstructionError,
    TextEncoder,
    get_text_encoder,
)
from policy.vision import ResNet18GN


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny networks: one thread is as fast alone and far faster on a shared, busy CPU
    (two OpenMP threads waiting for each other on an oversubscribed machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# ---- vision -------------------------------------------------------------------------------


@pytest.mark.parametrize("size, side", [(96, 3), (224, 7)])
def test_resnet_shapes_at_both_image_sizes(size: int, side: int) -> None:
    torch.manual_seed(0)
    net = ResNet18GN(width=8, out_dim=32)
    x = torch.rand(2, 3, size, size)
    assert net(x).shape == (2, 32)
    features = net.spatial_features(x)
    assert features.shape == (2, 64, side, side)
    assert net.feature_size(size) == side
    assert net.feature_channels == 64


def test_resnet_layout_is_resnet18() -> None:
    net = ResNet18GN(width=64, out_dim=None)
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size != (1, 1)]
    # stem + 4 stages x 2 blocks x 2 convs = 17 (+ the final fc makes ResNet-18's 18 layers)
    assert len(convs) == 17
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    assert any(isinstance(m, torch.nn.GroupNorm) for m in net.modules())
    # torchvision's resnet18 without its fc layer has 11.18 M parameters
    assert 11.0e6 < sum(p.numel() for p in net.parameters()) < 11.4e6


def test_film_changes_features_once_trained_and_starts_as_identity() -> None:
    torch.manual_seed(0)
    net = ResNet18GN(width=8, out_dim=16, film_dim=5)
    x = torch.rand(2, 3, 96, 96)
    a, b = torch.randn(2, 5), torch.randn(2, 5)
    # zero-initialised FiLM: the conditioning does nothing until it is trained
    torch.testing.assert_close(net(x, a), net(x))
    for block in net.blocks:
        torch.nn.init.normal_(block.film.weight, std=0.1)
    assert net(x, a).shape == (2, 16)
    assert not torch.allclose(net(x, a), net(x, b))


def test_resnet_stages_option_keeps_a_finer_map() -> None:
    net = ResNet18GN(width=8, out_dim=None, stages=3)
    assert net.spatial_features(torch.rand(1, 3, 96, 96)).shape == (1, 32, 6, 6)
    assert net.out_dim == 32


def test_resnet_rejects_bad_images() -> None:
    net = ResNet18GN(width=8, out_dim=8, film_dim=4)
    with pytest.raises(ConfigError, match="shape"):
        net(torch.rand(2, 96, 96, 3))
    with pytest.raises(ConfigError, match="uint8"):
        net(torch.zeros(1, 3, 96, 96, dtype=torch.uint8))
    with pytest.raises(ConfigError, match="0..255"):
        net(torch.full((1, 3, 96, 96), 200.0))
    with pytest.raises(ConfigError, match="FiLM"):
        net(torch.rand(2, 3, 96, 96), torch.rand(2, 3))
    with pytest.raises(ConfigError, match="width"):
        ResNet18GN(width=0)


# ---- language -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def encoder() -> TextEncoder:
    return get_text_encoder()


def test_embeddings_are_unit_norm_and_cached(encoder: TextEncoder) -> None:
    assert EMBEDDING_MODEL == "all-MiniLM-L6-v2"
    texts = ["scoop the duck out of the water", "hit the drum three times"]
    vectors = encoder.encode(texts)
    assert vectors.shape == (2, EMBEDDING_DIM) and vectors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    again = encoder.encode([texts[1], texts[0], texts[1]])
    np.testing.assert_array_equal(again, vectors[[1, 0, 1]])
    # a caller that edits the returned array must not corrupt the cache
    again[:] = 0
    np.testing.assert_array_equal(encoder.encode_one(texts[0]), vectors[0])
    assert get_text_encoder() is encoder


def test_paraphrases_are_closer_than_other_tasks(encoder: TextEncoder) -> None:
    duck, paraphrase, drum = encoder.encode(
        ["scoop the duck out of the water", "lift the rubber duck from the tank", "beat the drum"]
    )
    assert duck @ paraphrase > duck @ drum + 0.2


@pytest.mark.parametrize("bad, message", [([], "empty"), ([""], "empty"), (["ok", 3], "strings")])
def test_bad_instructions_give_clear_errors(encoder: TextEncoder, bad, message: str) -> None:
    with pytest.raises(InstructionError, match=message):
        encoder.encode(bad)
    assert issubclass(InstructionError, PolicyError)


def test_one_string_is_not_a_list(encoder: TextEncoder) -> None:
    with pytest.raises(InstructionError, match="list"):
        encoder.encode("one string, not a list")
