"""Tests for selfmon_ros.camera: the ResNet-152, its weights files, images -> features -> /observation rows.

Weights are random (a network initialised here and saved in torchvision's file layout): that
the network computes torchvision's ResNet-152 itself is checked against torchvision by
scripts/check_torchvision_resnet.py, which needs torchvision and so runs elsewhere. The
views are small (64 pixels): the network is fully convolutional up to its global pool.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

import fixtures
from fixtures import STAR
from graph_sim.env import BatchEnv
from graph_sim.panorama import N_VIEWS
from selfmon_ros import camera, messages
from selfmon_ros.camera import WeightsError
from selfmon_ros.messages import MessageError

TORCHVISION_RESNET152_PARAMETERS = 60_192_808  # torchvision.models.resnet152(): its documented num_params
FC_PARAMETERS = 2048 * 1000 + 1000
SMALL = 64  # pixels of a test view
TOPIC = messages.TOPIC_PANORAMA_VIEWS


@pytest.fixture(autouse=True)
def one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def weights_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return camera.save_random_weights(tmp_path_factory.mktemp("weights") / "resnet152_random.pth", seed=0)


@pytest.fixture(scope="module")
def encoder(weights_file: Path) -> camera.PanoramaEncoder:
    return camera.PanoramaEncoder(camera.load_weights(weights_file), image_size=SMALL)


def random_views(count: int = N_VIEWS, height: int = SMALL, width: int = SMALL, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (count, height, width, 3), dtype=np.uint8)


# -------------------------------------------------------------------------------- the network


def test_the_network_is_resnet152_with_torchvision_parameters_and_keys() -> None:
    model = camera.ResNet152()
    assert camera.parameter_count(model) + FC_PARAMETERS == TORCHVISION_RESNET152_PARAMETERS
    blocks = [m for m in model.modules() if isinstance(m, camera.Bottleneck)]
    assert len(blocks) == sum((3, 8, 36, 3)) == 50  # 50 blocks x 3 convolutions + the stem + fc = 152 layers
    keys = model.state_dict().keys()
    assert len(keys) == 930  # torchvision's resnet152().state_dict() has 932 with fc.weight and fc.bias
    for key in ("conv1.weight", "bn1.running_var", "layer1.0.downsample.0.weight", "layer1.0.downsample.1.bias",
                "layer3.35.conv2.weight", "layer4.2.bn3.num_batches_tracked"):  # fmt: skip
        assert key in keys
    downsampled = [name for name, m in model.named_modules() if isinstance(m, camera.Bottleneck) and m.downsample]
    assert downsampled == ["layer1.0", "layer2.0", "layer3.0", "layer4.0"]
    # v1.5: the stride sits on the 3x3 convolution (and the projection), not on the first 1x1
    assert model.layer2[0].conv1.stride == (1, 1) and model.layer2[0].conv2.stride == (2, 2)
    assert model.layer3[0].downsample[0].stride == (2, 2)


def test_features_are_2048_non_negative_values_per_view_for_any_image_size(encoder: camera.PanoramaEncoder) -> None:
    features = encoder.encode(random_views())
    assert features.shape == (N_VIEWS, camera.FEATURE_DIM) and features.dtype == np.float32
    assert np.isfinite(features).all() and (features >= 0).all()  # a ReLU before the average pool
    assert (features > 0).mean() > 0.5
    oblong = camera.PanoramaEncoder(encoder.model, image_size=camera.MIN_IMAGE_SIZE).encode(random_views(2, 40, 72))
    assert oblong.shape == (2, camera.FEATURE_DIM)


def test_encoding_is_deterministic_and_independent_of_the_batch_size(encoder: camera.PanoramaEncoder) -> None:
    views = random_views(seed=3)
    first = encoder.encode(views)
    np.testing.assert_array_equal(encoder.encode(views), first)
    scale = np.abs(first).max()  # other batches round otherwise: equal up to float32 rounding, not bit for bit
    in_fives = camera.PanoramaEncoder(encoder.model, image_size=SMALL, batch_size=5).encode(views)
    np.testing.assert_allclose(in_fives, first, rtol=0, atol=1e-5 * scale)
    alone = encoder.encode(views[7:8])  # a view's features do not depend on the others of its batch
    np.testing.assert_allclose(alone[0], first[7], rtol=0, atol=1e-5 * scale)
    assert np.abs(first[0] - first[1]).max() > 1e-2 * scale  # different views, different features


def test_imagenet_normalisation_and_resizing() -> None:
    mean, std = np.array(camera.IMAGENET_MEAN), np.array(camera.IMAGENET_STD)
    images = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1).expand(2, 3, 4, 5)
    assert torch.allclose(camera.normalise(images), torch.zeros(2, 3, 4, 5), atol=1e-6)
    white = camera.normalise(torch.ones(1, 3, 2, 2))
    np.testing.assert_allclose(white[0, :, 0, 0].numpy(), (1 - mean) / std, rtol=1e-6)

    encoder = camera.PanoramaEncoder(camera.ResNet152(), image_size=SMALL)
    views = np.zeros((1, SMALL, SMALL, 3), dtype=np.uint8)
    views[..., 0] = 255  # pure red: R = 1, G = B = 0
    prepared = encoder.prepare(views)
    assert prepared.shape == (1, 3, SMALL, SMALL)  # already at image_size: not resized
    expected = (np.array([1.0, 0.0, 0.0]) - mean) / std
    np.testing.assert_allclose(prepared[0, :, 3, 3].numpy(), expected, rtol=1e-6)

    assert camera.resized_shape(480, 640, 224) == (224, 298)  # torchvision's Resize(224): aspect kept
    assert camera.resized_shape(640, 480, 224) == (298, 224)
    assert encoder.prepare(random_views(1, 48, 96)).shape == (1, 3, SMALL, 128)
    with pytest.raises(ValueError, match=r"\(N, H, W, 3\) uint8 RGB"):
        encoder.prepare(random_views(1).astype(np.float32))
    with pytest.raises(ValueError, match="image_size must be >= 32"):
        camera.PanoramaEncoder(camera.ResNet152(), image_size=16)


# -------------------------------------------------------------------------------- weights files


def test_a_torchvision_layout_file_loads_unchanged_and_its_fc_is_ignored(weights_file: Path) -> None:
    saved = torch.load(weights_file, weights_only=True)
    assert {"fc.weight", "fc.bias"} <= set(saved)
    model = camera.load_weights(weights_file)
    assert not model.training
    loaded = model.state_dict()
    assert set(loaded) == set(saved) - {"fc.weight", "fc.bias"}
    for key in ("conv1.weight", "layer3.17.bn2.running_mean", "layer4.0.downsample.0.weight"):
        assert torch.equal(loaded[key], saved[key])


def test_a_missing_weights_file_is_an_error_naming_it_and_how_to_make_one(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere.pth"
    with pytest.raises(FileNotFoundError, match=f"{missing}: no such weights file.*torchvision.models.resnet152"):
        camera.load_weights(missing)
    with pytest.raises(WeightsError, match="no weights file given"):
        camera.load_weights("")


def test_a_file_that_is_not_a_state_dict_is_an_error_naming_it(tmp_path: Path) -> None:
    text = tmp_path / "notes.pth"
    text.write_text("not weights")
    with pytest.raises(WeightsError, match=f"{text}: not a torch state_dict file"):
        camera.load_weights(text)
    listed = tmp_path / "list.pth"
    torch.save([torch.zeros(1)], listed)
    with pytest.raises(WeightsError, match=f"{listed}: expected a state_dict .*got list"):
        camera.load_weights(listed)


def test_wrong_or_missing_keys_in_a_file_are_errors_naming_file_and_key(tmp_path: Path) -> None:
    reference = camera.ResNet152().state_dict()
    unknown = tmp_path / "unknown.pth"
    torch.save({"conv1.weight": reference["conv1.weight"], "head.weight": torch.zeros(3)}, unknown)
    with pytest.raises(WeightsError, match=f"{unknown}: key 'head.weight' is not a ResNet-152 key; 1 unknown"):
        camera.load_weights(unknown)
    partial = tmp_path / "partial.pth"
    torch.save({"conv1.weight": reference["conv1.weight"]}, partial)
    with pytest.raises(WeightsError, match=f"{partial}: key 'bn1.weight' is missing; 929 of 930 keys missing"):
        camera.load_weights(partial)


def test_state_dict_checks_name_the_key_of_a_wrong_shape_dtype_or_value() -> None:
    good = camera.ResNet152().state_dict()

    def changed(key: str, value: object) -> dict:
        return {**good, key: value}

    with pytest.raises(WeightsError, match=r"w.pth: key 'layer3.7.conv2.weight' has shape \(256, 256, 1, 1\), "
                                           r"expected \(256, 256, 3, 3\)"):  # fmt: skip
        camera.check_state_dict(changed("layer3.7.conv2.weight", torch.zeros(256, 256, 1, 1)), "w.pth")
    with pytest.raises(WeightsError, match="key 'bn1.bias' has dtype torch.int64, expected floating point"):
        camera.check_state_dict(changed("bn1.bias", torch.zeros(64, dtype=torch.int64)), "w.pth")
    with pytest.raises(WeightsError, match="key 'layer1.0.bn3.weight' has non-finite values"):
        camera.check_state_dict(changed("layer1.0.bn3.weight", torch.full((256,), math.nan)), "w.pth")
    with pytest.raises(WeightsError, match="key 'bn1.weight' is a list, expected a tensor"):
        camera.check_state_dict(changed("bn1.weight", [1.0] * 64), "w.pth")
    wrapped = {f"module.{key}": value for key, value in good.items()}
    with pytest.raises(WeightsError, match="'module.conv1.weight' is not a ResNet-152 key .*strip the prefix"):
        camera.check_state_dict(wrapped, "w.pth")
    half = {key: value.half() if value.is_floating_point() else value for key, value in good.items()}
    assert set(camera.check_state_dict(half, "w.pth")) == set(good)  # other float types are converted on load


# ------------------------------------------------------------------- features -> /observation rows


@pytest.mark.parametrize("heading", [0.0, 0.26, math.pi / 2 + 0.1, 3.0, 2 * math.pi - 0.2])
def test_observation_rows_are_the_rows_the_sim_builds_from_the_same_panorama(heading: float) -> None:
    world = fixtures.make_world()
    env = BatchEnv(world, fixtures.feature_source)
    for scan, start in [(STAR, "c"), (STAR, "up"), (fixtures.CORRIDOR, "a1"), (fixtures.DEADEND, "b0")]:
        episode = fixtures.instruction(scan, [start], heading=heading, instr_id="5_0")
        observation = env.reset([episode])[0]
        key = messages.make_key(observation.instr_id, observation.step)
        actions = messages.navigable_fields(key, observation.candidates).actions  # what /navigable carries
        rows = camera.observation_rows(fixtures.panorama(scan, start), actions, observation.heading)
        np.testing.assert_array_equal(rows, observation.features)
        views = camera.candidate_views(observation.heading, actions)
        assert views.tolist() == [c.view_index for c in observation.candidates]


def test_observation_rows_of_the_star_hub_take_each_candidate_s_view() -> None:
    env = BatchEnv(fixtures.make_world([STAR]), fixtures.feature_source)
    observation = env.reset([fixtures.instruction(STAR, ["c"], heading=0.0)])[0]
    actions = messages.navigable_fields("0_0/0", observation.candidates).actions
    assert camera.candidate_views(0.0, actions).tolist() == [3, 12, 15, 15, 18, 21, 24]  # down, n, e, e_far, s, w, up
    turned = camera.candidate_views(math.pi, messages.navigable_fields("0_0/0", env.reset(
        [fixtures.instruction(STAR, ["c"], heading=math.pi)])[0].candidates).actions)  # fmt: skip
    assert turned.tolist() == [3, 12, 15, 15, 18, 21, 24]  # world-frame views: the agent's heading does not move them


# -------------------------------------------------------------------------- the view images' contract


def test_view_tags_name_the_step_and_the_view() -> None:
    assert camera.view_tag("ep/1_0/3", 35) == "ep/1_0/3#35"
    assert camera.parse_view_tag("ep/1_0/3#35", TOPIC) == ("ep/1_0/3", 35)
    for bad, problem in [
        ("ep_0/3", "expected '<instr_id>/<step>#<view>'"),
        ("ep_0/3#", "expected '<instr_id>/<step>#<view>'"),
        ("ep_0/3#-1", "expected '<instr_id>/<step>#<view>'"),
        ("ep_0/3#36", "view 36 is not one of 0..35"),
        ("ep_0#4", "expected '<instr_id>/<step>'"),
    ]:
        with pytest.raises(MessageError, match=f"topic {TOPIC}.*field 'header.frame_id': {problem}"):
            camera.parse_view_tag(bad, TOPIC)
    with pytest.raises(ValueError, match="view must be 0..35"):
        camera.view_tag("ep_0/3", 36)


def test_view_images_of_every_encoding_and_row_padding_give_the_same_rgb() -> None:
    rgb = random_views(1, 5, 7)[0]
    tag = "e_0/2#4"
    image = camera.check_view_image(tag, "rgb8", 5, 7, 21, rgb.tobytes(), TOPIC)
    assert (image.key, image.view) == ("e_0/2", 4)
    np.testing.assert_array_equal(image.rgb, rgb)
    bgr = rgb[:, :, ::-1]
    np.testing.assert_array_equal(camera.check_view_image(tag, "bgr8", 5, 7, 21, bgr.tobytes(), TOPIC).rgb, rgb)
    padded = np.zeros((5, 24), dtype=np.uint8)  # rows of 24 bytes, 21 used
    padded[:, :21] = rgb.reshape(5, 21)
    np.testing.assert_array_equal(camera.check_view_image(tag, "rgb8", 5, 7, 24, padded.tobytes(), TOPIC).rgb, rgb)
    bgra = np.concatenate([bgr, np.full((5, 7, 1), 255, np.uint8)], axis=2)
    np.testing.assert_array_equal(camera.check_view_image(tag, "bgra8", 5, 7, 28, bgra.tobytes(), TOPIC).rgb, rgb)


def test_malformed_view_images_are_refused_naming_the_field() -> None:
    data = bytes(5 * 21)
    cases = [
        (("e_0/2#4", "mono8", 5, 7, 7, bytes(35)), "field 'encoding': 'mono8' is not one of rgb8, bgr8"),
        (("e_0/2#4", "rgb8", 5, 5000, 15000, b""), "field 'height/width': 5000 x 5 pixels: each side must be"),
        (("e_0/2#4", "rgb8", 0, 7, 21, b""), "field 'height/width'"),
        (("e_0/2#4", "rgb8", 5, 7, 20, data), "field 'step': 20 bytes per row, fewer than width x 3 = 21"),
        (("e_0/2#4", "rgb8", 5, 7, 21, data[:-1]), "field 'data': 104 bytes, expected step x height = 105"),
        (("e_0/2", "rgb8", 5, 7, 21, data), "field 'header.frame_id'"),
    ]
    for fields, problem in cases:
        with pytest.raises(MessageError, match=problem):
            camera.check_view_image(*fields, TOPIC, max_side=4096)


def test_stack_views_needs_all_36_in_order() -> None:
    views = {k: np.full((2, 3, 3), k, dtype=np.uint8) for k in reversed(range(N_VIEWS))}
    stacked = camera.stack_views(views)
    assert stacked.shape == (N_VIEWS, 2, 3, 3) and stacked[:, 0, 0, 0].tolist() == list(range(N_VIEWS))
    del views[17]
    with pytest.raises(KeyError):
        camera.stack_views(views)
