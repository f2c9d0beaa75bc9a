"""Camera panoramas as view features: ResNet-152 pool5 (2048 values per view), ROS-free.

The network is torchvision's ResNet-152 (v1.5: the stride of a downsampling block is on its
3x3 convolution) written in plain torch under torchvision's ``state_dict`` key names, so a
file saved with ``torch.save(torchvision.models.resnet152(weights=...).state_dict(), path)``
loads unchanged while torchvision itself is not needed (no torchvision build matches this
project's torch pin). The classifier ``fc`` is not part of the model: its keys in a file
are ignored. Nothing is ever downloaded.

A panorama is the 36 views of msg_docs/conventions.md; :func:`observation_rows` turns its
(36, 2048) features into the ``/observation`` rows of one step, the rows the sim builds from
a features TSV. The view images' topic contract (tags, encodings) is here too, as plain
values; the node (:mod:`selfmon_ros.features_node`) is the ROS half. msg_docs/panorama_views.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from graph_sim.panorama import N_VIEWS, ActionSet, Candidate, candidate_features, view_index
from selfmon_ros.messages import MessageError, parse_key, quote

FEATURE_DIM = 2048  # pool5: the R2R ResNet-152 features' D
BLOCKS = (3, 8, 36, 3)  # Bottleneck blocks of layer1..layer4: ResNet-152
WIDTHS = (64, 128, 256, 512)  # bottleneck width of each stage
STRIDES = (1, 2, 2, 2)
EXPANSION = 4  # a Bottleneck's output has 4x its width
STEM_WIDTH = 64
BN_EPS = 1e-5
IGNORED_PREFIXES = ("fc.",)  # torchvision's classifier: in its files, not in this model
IMAGENET_CLASSES = 1000  # rows of that classifier
IMAGENET_MEAN = (0.485, 0.456, 0.406)  # RGB, of images scaled to [0, 1] (torchvision's weights)
IMAGENET_STD = (0.229, 0.224, 0.225)
DEFAULT_IMAGE_SIZE = 224  # the shorter side a view is resized to (torchvision's ImageNet evaluation size)
MIN_IMAGE_SIZE = 32  # the network halves the image five times
RANDOM_RESIDUAL_SCALE = 0.2  # init_random's residual branches: features stay near unit scale
MAKE_WEIGHTS_HINT = (
    "save one where torchvision is installed: "
    "torch.save(torchvision.models.resnet152(weights='IMAGENET1K_V1').state_dict(), 'resnet152.pth') "
    "(README: Camera features)"
)


# -- the network -----------------------------------------------------------------------------


def _conv(inputs: int, outputs: int, kernel: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(inputs, outputs, kernel, stride=stride, padding=kernel // 2, bias=False)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (carrying the stride), 1x1 expand, plus the (projected) input; ReLU."""

    def __init__(self, inputs: int, width: int, stride: int) -> None:
        super().__init__()
        outputs = width * EXPANSION
        self.conv1 = _conv(inputs, width, 1)
        self.bn1 = nn.BatchNorm2d(width, eps=BN_EPS)
        self.conv2 = _conv(width, width, 3, stride)
        self.bn2 = nn.BatchNorm2d(width, eps=BN_EPS)
        self.conv3 = _conv(width, outputs, 1)
        self.bn3 = nn.BatchNorm2d(outputs, eps=BN_EPS)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Sequential | None = None
        if stride != 1 or inputs != outputs:  # keys downsample.0 (conv), downsample.1 (bn)
            self.downsample = nn.Sequential(_conv(inputs, outputs, 1, stride), nn.BatchNorm2d(outputs, eps=BN_EPS))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet152(nn.Module):
    """ResNet-152 up to pool5: (N, 3, H, W) normalised images -> (N, 2048), any H, W >= 32."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, STEM_WIDTH, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(STEM_WIDTH, eps=BN_EPS)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        inputs = STEM_WIDTH
        for stage, (blocks, width, stride) in enumerate(zip(BLOCKS, WIDTHS, STRIDES, strict=True), start=1):
            layer = []
            for block in range(blocks):
                layer.append(Bottleneck(inputs, width, stride if block == 0 else 1))
                inputs = width * EXPANSION
            self.add_module(f"layer{stage}", nn.Sequential(*layer))
        self.avgpool = nn.AdaptiveAvgPool2d(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(self.avgpool(x), 1)


def init_random(model: ResNet152, seed: int) -> ResNet152:
    """An untrained network for tests, benchmarks and dry runs: He-normal convolutions (fan-out), unit batch norms.

    The last batch norm of each block scales its branch by :data:`RANDOM_RESIDUAL_SCALE`: at 1
    the 50 residual sums grow the features to ~1e7, where float32 rounding swamps comparisons.
    """
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.Conv2d):
                fan_out = module.out_channels * module.kernel_size[0] * module.kernel_size[1]
                module.weight.normal_(0.0, math.sqrt(2.0 / fan_out), generator=generator)
            elif isinstance(module, nn.BatchNorm2d):
                module.reset_parameters()
            if isinstance(module, Bottleneck):
                module.bn3.weight.fill_(RANDOM_RESIDUAL_SCALE)
    return model


def save_random_weights(path: str | Path, seed: int = 0) -> Path:
    """An untrained network's weights in the layout of torchvision's files (``fc`` included), for tests and dry runs."""
    state = dict(init_random(ResNet152(), seed).state_dict())
    generator = torch.Generator().manual_seed(seed)
    state["fc.weight"] = torch.randn(IMAGENET_CLASSES, FEATURE_DIM, generator=generator) * 0.01
    state["fc.bias"] = torch.zeros(IMAGENET_CLASSES)
    torch.save(state, path)
    return Path(path)


# -- weights --------------------------------------------------------------------------------


class WeightsError(ValueError):
    """A weights file that is not a ResNet-152 state_dict; the message names the file and the key."""


def check_state_dict(
    state: Any, path: str | Path, expected: Mapping[str, torch.Tensor] | None = None
) -> dict[str, torch.Tensor]:
    """The entries of ``state`` this model takes, each checked against its name, shape and values.

    ``fc.*`` is left out; a missing or unknown key, a wrong shape or dtype and a non-finite
    value are errors naming ``path`` and the key. ``expected``: a ResNet152's own state_dict.
    """
    if not isinstance(state, Mapping):
        raise WeightsError(
            f"{path}: expected a state_dict (a mapping of parameter names to tensors), got {type(state).__name__}"
        )
    expected = ResNet152().state_dict() if expected is None else expected
    taken = {k: v for k, v in state.items() if not (isinstance(k, str) and k.startswith(IGNORED_PREFIXES))}
    missing = [key for key in expected if key not in taken]
    unknown = [key for key in taken if key not in expected]
    if unknown:
        hint = " (saved from a wrapped model? strip the prefix)" if str(unknown[0]).startswith("module.") else ""
        raise WeightsError(
            f"{path}: key {quote(unknown[0])} is not a ResNet-152 key{hint}; {len(unknown)} unknown key(s)"
        )
    if missing:
        raise WeightsError(f"{path}: key {missing[0]!r} is missing; {len(missing)} of {len(expected)} keys missing")
    for key, reference in expected.items():
        tensor = taken[key]
        if not isinstance(tensor, torch.Tensor):
            raise WeightsError(f"{path}: key {key!r} is a {type(tensor).__name__}, expected a tensor")
        if tuple(tensor.shape) != tuple(reference.shape):
            raise WeightsError(
                f"{path}: key {key!r} has shape {tuple(tensor.shape)}, expected {tuple(reference.shape)}"
            )
        if reference.is_floating_point():
            if not tensor.is_floating_point():
                raise WeightsError(f"{path}: key {key!r} has dtype {tensor.dtype}, expected floating point")
            if not bool(torch.isfinite(tensor).all()):
                raise WeightsError(f"{path}: key {key!r} has non-finite values")
    return taken


def load_weights(path: str | Path) -> ResNet152:
    """The network with the weights of ``path`` (a torchvision ResNet-152 state_dict), in eval mode, on CPU."""
    if not str(path):
        raise WeightsError(f"no weights file given: {MAKE_WEIGHTS_HINT}")
    file = Path(path)
    if not file.is_file():
        raise FileNotFoundError(f"{file}: no such weights file; {MAKE_WEIGHTS_HINT}")
    try:
        state = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001  (pickle, zip and torch errors alike: not a weights file)
        raise WeightsError(f"{file}: not a torch state_dict file ({type(error).__name__}: {error})") from None
    model = ResNet152()
    model.load_state_dict(check_state_dict(state, file, model.state_dict()), strict=True)
    return model.eval()


def parameter_count(model: nn.Module) -> int:
    return sum(parameter.numel() for parameter in model.parameters())


# -- images -> features ------------------------------------------------------------------------


def resized_shape(height: int, width: int, size: int) -> tuple[int, int]:
    """(height, width) with the shorter side ``size`` and the aspect kept (torchvision's ``Resize(size)``)."""
    if height <= width:
        return size, int(size * width / height)
    return int(size * height / width), size


def normalise(images: torch.Tensor) -> torch.Tensor:
    """ImageNet normalisation of (N, 3, H, W) RGB values in [0, 1]: per channel (x - mean) / std."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=images.dtype).view(1, 3, 1, 1)
    return (images - mean) / std


@dataclass
class PanoramaEncoder:
    """Views (uint8 RGB images) -> pool5 features: resized, normalised, ``batch_size`` views per pass."""

    model: ResNet152
    image_size: int = DEFAULT_IMAGE_SIZE  # the shorter side of each view, in pixels; the aspect is kept
    batch_size: int = N_VIEWS

    def __post_init__(self) -> None:
        if self.image_size < MIN_IMAGE_SIZE:
            raise ValueError(f"image_size must be >= {MIN_IMAGE_SIZE}, got {self.image_size}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        self.model.eval()

    def prepare(self, views: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 RGB -> (N, 3, h, w) float32, resized and normalised: the network's input."""
        array = np.asarray(views)
        if array.ndim != 4 or array.shape[-1] != 3 or array.dtype != np.uint8 or array.shape[0] < 1:
            raise ValueError(f"views must be a (N, H, W, 3) uint8 RGB array, got {array.dtype} {array.shape}")
        images = torch.from_numpy(np.ascontiguousarray(array)).permute(0, 3, 1, 2).float().div_(255.0)
        shape = resized_shape(array.shape[1], array.shape[2], self.image_size)
        if shape != tuple(array.shape[1:3]):
            images = functional.interpolate(images, size=shape, mode="bilinear", align_corners=False, antialias=True)
        return normalise(images)

    @torch.inference_mode()
    def encode(self, views: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) uint8 RGB views -> (N, 2048) float32 pool5 features, row n of view n."""
        images = self.prepare(views)
        parts = [self.model(batch) for batch in torch.split(images, self.batch_size)]
        return torch.cat(parts).numpy()


# -- features -> /observation rows --------------------------------------------------------------


def candidate_views(heading: float, actions: ActionSet) -> np.ndarray:
    """The view (of 36) of each candidate of ``actions`` for an agent at world ``heading``, standing level."""
    return view_index(heading + actions.rel_headings[1:], actions.rel_elevations[1:]).reshape(-1)


def observation_rows(panorama: np.ndarray, actions: ActionSet, heading: float) -> np.ndarray:
    """The ``/observation`` matrix of one step: STOP (zeros), then each candidate's view feature + orientation code.

    ``panorama`` is the (36, D) features of the views in conventions order (world headings),
    ``actions`` the step's ``/navigable``, ``heading`` the agent's world heading (``/agent_pose``).
    """
    views = candidate_views(heading, actions)
    candidates = [
        Candidate(name, int(view), heading + float(rel_h), float(rel_e), float(rel_h), float(rel_e), float(d))
        for name, view, rel_h, rel_e, d in zip(
            actions.viewpoints, views, actions.rel_headings[1:], actions.rel_elevations[1:], actions.distances[1:],
            strict=True,
        )
    ]  # fmt: skip
    return candidate_features(np.asarray(panorama, dtype=np.float32), candidates)


# -- the view images' contract (msg_docs/panorama_views.md) ----------------------------------------------

VIEW_SEPARATOR = "#"  # header.frame_id = "<instr_id>/<step>#<view>"
# encoding -> (bytes per pixel, the RGB channels' positions)
ENCODINGS: dict[str, tuple[int, tuple[int, int, int]]] = {
    "rgb8": (3, (0, 1, 2)),
    "bgr8": (3, (2, 1, 0)),
    "rgba8": (4, (0, 1, 2)),
    "bgra8": (4, (2, 1, 0)),
}
DEFAULT_MAX_IMAGE_SIDE = 4096


def view_tag(key: str, view: int) -> str:
    """What a view image's ``header.frame_id`` says: the step it belongs to and which view it is."""
    if isinstance(view, bool) or not 0 <= int(view) < N_VIEWS:
        raise ValueError(f"view must be 0..{N_VIEWS - 1}, got {view!r}")
    return f"{key}{VIEW_SEPARATOR}{int(view)}"


def parse_view_tag(tag: str, topic: str) -> tuple[str, int]:
    """``(key, view)`` of a view image's ``header.frame_id`` ``"<instr_id>/<step>#<view>"``."""
    key, separator, view_text = tag.rpartition(VIEW_SEPARATOR)
    if not separator or not view_text.isascii() or not view_text.isdigit():
        raise MessageError(
            topic, "header.frame_id", f"expected '<instr_id>/<step>{VIEW_SEPARATOR}<view>', got {quote(tag)}"
        )
    parse_key(key, topic, "header.frame_id")
    view = int(view_text)
    if view >= N_VIEWS:
        raise MessageError(topic, "header.frame_id", f"view {view} is not one of 0..{N_VIEWS - 1}", key)
    return key, view


@dataclass(frozen=True)
class ViewImage:
    """One received view: its step's key, its index (0..35) and its pixels, (H, W, 3) uint8 RGB."""

    key: str
    view: int
    rgb: np.ndarray


def check_view_image(
    tag: str,
    encoding: str,
    height: int,
    width: int,
    step: int,
    data: Any,
    topic: str,
    max_side: int = DEFAULT_MAX_IMAGE_SIDE,
) -> ViewImage:
    """A received view image's fields, validated (sizes before any pixel is read) and converted to RGB."""
    key, view = parse_view_tag(tag, topic)
    if encoding not in ENCODINGS:
        raise MessageError(topic, "encoding", f"{quote(encoding)} is not one of {', '.join(ENCODINGS)}", key)
    if not 0 < height <= max_side or not 0 < width <= max_side:
        problem = f"{width} x {height} pixels: each side must be 1..{max_side} (parameter max_image_side)"
        raise MessageError(topic, "height/width", problem, key)
    channels, order = ENCODINGS[encoding]
    if step < width * channels:
        problem = f"{step} bytes per row, fewer than width x {channels} = {width * channels} for {encoding}"
        raise MessageError(topic, "step", problem, key)
    if len(data) != step * height:
        raise MessageError(topic, "data", f"{len(data)} bytes, expected step x height = {step * height}", key)
    rows = np.frombuffer(data, dtype=np.uint8).reshape(height, step)
    pixels = rows[:, : width * channels].reshape(height, width, channels)
    return ViewImage(key, view, np.ascontiguousarray(pixels[:, :, list(order)]))


def stack_views(views: Mapping[int, np.ndarray] | Sequence[np.ndarray]) -> np.ndarray:
    """The 36 views of a panorama in view order as one (36, H, W, 3) array."""
    images = [views[k] for k in range(N_VIEWS)]
    return np.stack(images)
