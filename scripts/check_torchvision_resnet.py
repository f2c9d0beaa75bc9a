#!/usr/bin/env python3
"""Check that selfmon_ros.camera's ResNet-152 computes what torchvision's does, from the same file.

Needs torchvision for its first half, which therefore runs in another environment (no
torchvision build matches this project's torch pin), e.g.
``python3.11 -m venv /tmp/tv && /tmp/tv/bin/pip install torch torchvision``:

    /tmp/tv/bin/python scripts/check_torchvision_resnet.py save /tmp/tv_check      # torchvision's side
    .venv/bin/python scripts/check_torchvision_resnet.py compare /tmp/tv_check     # this project's side

``save`` builds ``torchvision.models.resnet152()`` (random initialisation, batch norms randomised too,
seeded, eval mode),
writes its ``state_dict`` (fc included) and its pool5 outputs on random inputs, and the input
pipeline ``Resize(size) + Normalize(ImageNet)`` on float images; ``compare`` loads that file
with :func:`selfmon_ros.camera.load_weights` and prints the largest differences. Exit 1 when
a relative difference exceeds ``--tolerance``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parent.parent
WEIGHTS_NAME = "resnet152_random.pth"
REFERENCE_NAME = "reference.pt"
IMAGE_SIZE = 224


def save(out: Path, seed: int) -> None:
    import torchvision
    from torchvision.transforms import functional as tvf

    torch.manual_seed(seed)
    model = torchvision.models.resnet152(weights=None).eval()
    with torch.no_grad():  # batch norms unlike each other, so that no two of them can be swapped unnoticed
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.weight.uniform_(0.5, 1.5)
                module.bias.normal_(0.0, 0.1)
                module.running_mean.normal_(0.0, 0.1)
                module.running_var.uniform_(0.5, 1.5)
    parameters = sum(p.numel() for p in model.parameters())
    out.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), out / WEIGHTS_NAME)
    model.fc = torch.nn.Identity()  # what is left ends at pool5
    generator = torch.Generator().manual_seed(seed + 1)
    inputs = {
        "square": torch.randn(4, 3, IMAGE_SIZE, IMAGE_SIZE, generator=generator),
        "oblong": torch.randn(2, 3, 96, 160, generator=generator),
    }
    views = torch.randint(0, 256, (3, 120, 160, 3), dtype=torch.uint8, generator=generator)
    images = views.permute(0, 3, 1, 2).float() / 255.0
    prepared = tvf.normalize(tvf.resize(images, IMAGE_SIZE, antialias=True), mean=[0.485, 0.456, 0.406],
                             std=[0.229, 0.224, 0.225])  # fmt: skip
    with torch.inference_mode():
        pool5 = {name: model(batch) for name, batch in inputs.items()}
        views_pool5 = model(prepared)
    reference = {
        "inputs": inputs,
        "pool5": pool5,
        "views": views,
        "prepared": prepared,
        "views_pool5": views_pool5,
        "torch": str(torch.__version__),
        "torchvision": str(torchvision.__version__),
        "parameters": parameters,
    }
    torch.save(reference, out / REFERENCE_NAME)
    print(
        f"torchvision {torchvision.__version__} (torch {torch.__version__}): resnet152 with {parameters:,} parameters"
    )
    print(f"wrote {out / WEIGHTS_NAME} and {out / REFERENCE_NAME}")


def _difference(name: str, ours: torch.Tensor, theirs: torch.Tensor) -> float:
    absolute = float((ours - theirs).abs().max())
    scale = float(theirs.abs().max())
    relative = absolute / scale if scale else absolute
    print(f"| {name} | {tuple(theirs.shape)} | {scale:.4g} | {absolute:.3g} | {relative:.3g} |")
    return relative


def compare(out: Path, tolerance: float) -> int:
    sys.path.insert(0, str(REPO_ROOT))
    from selfmon_ros import camera

    reference = torch.load(out / REFERENCE_NAME, weights_only=True)
    model = camera.load_weights(out / WEIGHTS_NAME)
    encoder = camera.PanoramaEncoder(model, IMAGE_SIZE)
    ours_count = camera.parameter_count(model)
    print(
        f"reference: torchvision {reference['torchvision']} on torch {reference['torch']}, "
        f"{reference['parameters']:,} parameters; here: torch {torch.__version__}, {ours_count:,} parameters "
        f"without fc (+ {reference['parameters'] - ours_count:,} of fc)"
    )
    print("\n| output | shape | max abs value | max abs difference | relative |\n|---|---|---:|---:|---:|")
    worst = 0.0
    with torch.inference_mode():
        for name, batch in reference["inputs"].items():
            worst = max(worst, _difference(f"pool5, {name} inputs", model(batch), reference["pool5"][name]))
        prepared = encoder.prepare(reference["views"].numpy())
        worst = max(worst, _difference("Resize + Normalize", prepared, reference["prepared"]))
        features = torch.from_numpy(encoder.encode(reference["views"].numpy()))
        worst = max(worst, _difference("pool5 of uint8 views (encode)", features, reference["views_pool5"]))
    verdict = "agree" if worst <= tolerance else "DIFFER"
    print(f"\nlargest relative difference {worst:.3g} (tolerance {tolerance:g}): the networks {verdict}")
    return 0 if worst <= tolerance else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("step", choices=("save", "compare"))
    parser.add_argument("dir", type=Path, help="where save writes and compare reads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tolerance", type=float, default=1e-4, help="largest relative difference accepted")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    np.random.seed(args.seed)
    if args.step == "save":
        save(args.dir, args.seed)
        return 0
    return compare(args.dir, args.tolerance)


if __name__ == "__main__":
    sys.exit(main())
