"""Local feature extraction (ALIKED, DISK through the LightGlue API) into hloc's features.h5.

The file layout is hloc 1.5's `extract_features` exactly: one group per image name
with `keypoints` (N, 2) at original resolution in hloc's pixel convention (top-left pixel centre
at (0, 0)), `descriptors` (D, N), `keypoint_scores` (N,), `image_size` int64 (W, H) and the
`uncertainty` attribute on `keypoints`. Confs are small dicts as in hloc; where hloc is
importable, its own extractor confs (e.g. `superpoint_aachen`, `sift`) are run by hloc itself.
A name of ours means our conf whether or not hloc is installed: hloc's confs of the names we
define too are `hloc:aliked-n16` (no keypoint cap, resize_max 1024, float16 keypoints) and
`hloc:disk`, while our `aliked-n16` caps at 512 keypoints at full size, keypoints in float32,
into `feats-aliked-n16-k512.h5`.

Images are never up-sampled: `resize_max=None` keeps the original size, and a `resize_max`
only shrinks larger images (cv2 area interpolation, as hloc). Images are processed one by one
(batching same-size images through ALIKED is no faster on a CPU and needs a fixed keypoint
count): on the CPU one image per torch thread (`threads.spread_items`: faster than each image
on all threads, and the features equal a 1-thread run's; docs/performance.md). The extractor runs
on `device` (`--device`; default CUDA when available); under torchrun each rank extracts its
share of the images and rank 0 merges them (`gcsa_hloc.distributed`).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np
import torch
from tqdm import tqdm

from . import logger
from .backends import (check_known_conf, hloc_module, hloc_names, lightglue_module,
                       resolve_conf, resolve_device, running_hloc)
from .distributed import h5_share, init_distributed, on_first_rank, rank_note
from .errors import (FormatError, MissingInputError, UnknownNameError, UserError, command,
                     existing_dir, existing_file, output_dir, positive)
from .io import check_h5_output, output_path, read_image_list
from .threads import network_time, spread_items

confs = {
    "aliked-n16": {
        "output": "feats-aliked-n16-k512",
        "model": {
            "name": "aliked",
            "model_name": "aliked-n16",
            "max_num_keypoints": 512,
            "detection_threshold": 0.2,
        },
        "preprocessing": {"resize_max": None},
    },
    "aliked-t16": {
        "output": "feats-aliked-t16-k512",
        "model": {
            "name": "aliked",
            "model_name": "aliked-t16",
            "max_num_keypoints": 512,
            "detection_threshold": 0.2,
        },
        "preprocessing": {"resize_max": None},
    },
    "disk": {
        "output": "feats-disk-k512",
        "model": {"name": "disk", "max_num_keypoints": 512},
        "preprocessing": {"resize_max": None},
    },
}
DEFAULT_CONF = "aliked-n16"
# Keypoint detection noise in pixels (hloc: SuperPoint 2, others 1), scaled by the resize factor.
DETECTION_NOISE = {"aliked": 1.0, "disk": 1.0}
REQUIRED = ("keypoints", "descriptors", "image_size")  # datasets of a complete item
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")


class ImageDecodeError(FormatError):
    """An image file exists but cannot be decoded; the message names the image."""


def is_ours(conf: dict) -> bool:
    """Whether a local feature conf dict is run here (not by hloc)."""
    return conf.get("model", {}).get("name") in DETECTION_NOISE


def check_conf(conf: str | dict, flag: str | None = None) -> None:
    """Refuse a local feature conf that is neither ours nor hloc's (where hloc is importable);
    the UnknownNameError names `flag` (if given) and the known confs. Builds no model."""
    check_known_conf(conf, confs, "extract_features", "local feature", flag, is_ours)


def resolve(conf: str | dict) -> tuple[dict, bool]:
    """(conf dict, whether hloc runs it) of a local feature conf name or dict (`check_conf`)."""
    return resolve_conf(conf, confs, "extract_features", "local feature", is_ours)


def names() -> list[str]:
    """Every local feature conf name: ours, then hloc's where importable (its global
    descriptors left out, `hloc:<name>` for the names we define too)."""
    return [*confs, *hloc_names(confs, "extract_features",
                                lambda c: not c["output"].startswith("global-feats"))]


def build_extractor(model_conf: dict, device: torch.device) -> torch.nn.Module:
    """An ALIKED or DISK extractor (eval mode, on `device`) from the `model` part of a conf."""
    lg = lightglue_module()
    classes = {"aliked": lg.ALIKED, "disk": lg.DISK}
    name = model_conf["name"]
    if name not in classes:
        raise UnknownNameError(
            f"Unknown local feature model {name!r}; expected one of {sorted(classes)}."
        )
    kwargs = {k: v for k, v in model_conf.items() if k != "name"}
    return classes[name](**kwargs).eval().to(device)


def read_image(path: Path, name: str | None = None) -> np.ndarray:
    """An RGB uint8 (H, W, 3) image; MissingInputError / ImageDecodeError naming the image."""
    label = name or str(path)
    if Path(path).is_dir():
        raise FormatError(f"Image {label} at {path} is a folder, not an image file.")
    if not Path(path).is_file():
        raise MissingInputError(f"Image {label} does not exist at {path}.")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None or image.size == 0:
        raise ImageDecodeError(f"Image {label} at {path} could not be decoded.")
    return np.ascontiguousarray(image[..., ::-1])


def resize_image(image: np.ndarray, resize_max: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Shrink so that the longer side is at most `resize_max` (never up-sample).

    Returns the image and the per-axis scale original / resized (sx, sy).
    """
    h, w = image.shape[:2]
    if resize_max is None or max(h, w) <= resize_max:
        return image, np.ones(2)
    r = resize_max / max(h, w)
    size = (max(int(round(w * r)), 1), max(int(round(h * r)), 1))
    resized = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return resized, np.array([w / size[0], h / size[1]])


@torch.no_grad()
def extract_image(model: torch.nn.Module, image: np.ndarray, conf: dict) -> dict[str, np.ndarray]:
    """Features of one RGB image in hloc's layout (keypoints at original resolution),
    computed on the model's device."""
    h, w = image.shape[:2]
    resized, scale = resize_image(image, conf.get("preprocessing", {}).get("resize_max"))
    tensor = torch.from_numpy(resized).permute(2, 0, 1)[None].float().div(255)
    tensor = tensor.to(next(model.parameters()).device)
    with network_time():  # up to the copies to the CPU, which wait for a GPU's work
        pred = {k: v[0].cpu() for k, v in model({"image": tensor}).items()
                if k in ("keypoints", "descriptors", "keypoint_scores")}
    kp = pred["keypoints"].numpy().astype(np.float64)
    kp = (kp + 0.5) * scale - 0.5
    noise = DETECTION_NOISE[conf["model"]["name"]]
    return {
        "keypoints": kp.astype(np.float32),
        "descriptors": pred["descriptors"].T.numpy(),
        "keypoint_scores": pred["keypoint_scores"].numpy(),
        "image_size": np.array([w, h], np.int64),
        "uncertainty": float(noise * scale.mean()),
    }


def list_images(image_dir: Path, image_list: Path | Iterable[str] | None) -> list[str]:
    """Image names relative to `image_dir`: from a list file, an iterable, or all images found."""
    if image_list is None:
        names = sorted(
            p.relative_to(image_dir).as_posix()
            for p in Path(image_dir).rglob("*")
            if p.suffix in IMAGE_EXTENSIONS and p.is_file()
        )
        if not names:
            raise MissingInputError(f"No images ({', '.join(IMAGE_EXTENSIONS[:3])}) found in "
                                    f"{image_dir}.")
        return names
    if isinstance(image_list, (str, Path)):
        return read_image_list(image_list)
    return list(image_list)


def check_images(image_dir: Path, names: Sequence[str]) -> None:
    """Before any extraction: MissingInputError naming an image of `names` that is not a file
    in `image_dir`, ImageDecodeError naming one that no image reader recognises (its header is
    read, not the whole image)."""
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise MissingInputError(
            f"{len(missing)} image(s) of the list are not in the image folder {image_dir}, "
            f"e.g. {missing[:3]}"
        )
    for n in names:
        if not cv2.haveImageReader(str(image_dir / n)):
            raise ImageDecodeError(f"Image {n} at {image_dir / n} is not an image file that "
                                   "can be decoded.")


def _run_hloc(conf: dict, image_dir, export_dir, as_half, image_list, feature_path,
              overwrite) -> Path:
    """Delegate an hloc conf (`resolve`) to hloc.extract_features."""
    hloc = hloc_module("extract_features")
    logger.info("Running hloc's extract_features with hloc's conf %s (%s).",
                conf.get("model", {}).get("name"), conf.get("output"))
    with running_hloc("extract_features", conf):
        return Path(hloc.main(conf, Path(image_dir), export_dir, as_half=as_half,
                              image_list=image_list, feature_path=feature_path,
                              overwrite=overwrite))


def main(
    conf: str | dict,
    image_dir: Path,
    export_dir: Path | None = None,
    as_half: bool = True,
    image_list: Path | Sequence[str] | None = None,
    feature_path: Path | None = None,
    overwrite: bool = False,
    device: str | torch.device | None = None,
) -> Path:
    """Extract local features of the images into an hloc features file; returns its path.

    Same signature and semantics as hloc's extract_features.main: appends to an existing file,
    skips images already in it unless `overwrite`. `as_half` stores descriptors and scores in
    float16; keypoints always stay float32 (float16 would quantise them to 0.25 px at 320 px).
    Conf, device, paths and images are checked before the model is built (`check_conf`,
    `resolve_device`, `check_images`). Under torchrun each rank extracts a share of the
    images missing from the file (`distributed.h5_share`); hloc's confs run on rank 0 only.
    """
    conf, theirs = resolve(conf)
    d = init_distributed(device)
    if theirs:
        return on_first_rank(d, lambda: _run_hloc(conf, image_dir, export_dir, as_half,
                                                  image_list, feature_path, overwrite))
    image_dir = Path(image_dir)
    existing_dir("image_dir", image_dir)
    feature_path = output_path(feature_path, export_dir, conf, "feature_path")
    check_h5_output("feature_path", feature_path,
                    [image_list] if isinstance(image_list, (str, Path)) else [])
    names = list_images(image_dir, image_list)
    if not names:
        raise UserError(f"The image list {image_list} names no image.")
    half = np.float16 if as_half else np.float32
    with h5_share(d, feature_path, REQUIRED, lambda done: [n for n in names if n not in done],
                  batch_size=64, overwrite=overwrite) as (output, share):
        if not share.pending:
            logger.info("All %d images already in %s.", len(names), feature_path)
            return feature_path
        check_images(image_dir, share.pending)
        logger.info("Extracting %s features (gcsa_hloc's conf) of %d images into %s%s.",
                    conf["model"]["name"], len(share.items), feature_path, rank_note(d, share))
        model = build_extractor(conf["model"], d.device) if share.items else None
        extracted = spread_items(lambda n: extract_image(model, read_image(image_dir / n, n), conf),
                                 share.items, d.device)
        for name, feats in zip(share.items, tqdm(extracted, "features", len(share.items),
                                                 smoothing=0.1)):
            output.add(name, {
                "keypoints": feats["keypoints"],
                "descriptors": feats["descriptors"].astype(half),
                "keypoint_scores": feats["keypoint_scores"].astype(half),
                "image_size": feats["image_size"],  # last: the item is complete once it exists
            }, attrs={"keypoints": {"uncertainty": feats["uncertainty"]}})
    logger.info("Finished extracting features into %s.", feature_path)
    return feature_path


@command
def cli(argv: Sequence[str] | None = None) -> Path:
    """Entry point of `python -m gcsa_hloc.features`; bad input exits with one error line."""
    parser = argparse.ArgumentParser(description="Extract local features into an hloc h5 file.")
    parser.add_argument("--image_dir", type=Path, required=True)
    parser.add_argument("--export_dir", type=Path)
    parser.add_argument("--conf", default=DEFAULT_CONF,
                        help=f"ours: {sorted(confs)}; hloc's: "
                             f"{hloc_names(confs, 'extract_features') or 'need hloc'} "
                             "(hloc:NAME is hloc's conf of a name we define too)")
    parser.add_argument("--as_half", action="store_true")
    parser.add_argument("--image_list", type=Path)
    parser.add_argument("--feature_path", type=Path)
    parser.add_argument("--max_keypoints", type=int, help="override the conf's max keypoints")
    parser.add_argument("--resize_max", type=int, help="shrink longer image side to this")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (default: cuda if available)")
    args = parser.parse_args(argv)
    if args.export_dir is None and args.feature_path is None:
        parser.error("give --export_dir or --feature_path")
    check_conf(args.conf, "--conf")
    resolve_device(args.device)
    positive("--max_keypoints", args.max_keypoints)
    positive("--resize_max", args.resize_max)
    existing_dir("--image_dir", args.image_dir)
    existing_file("--image_list", args.image_list)
    inputs = [args.image_dir, args.image_list]
    output_dir("--export_dir", args.export_dir, inputs)
    check_h5_output("--feature_path", args.feature_path, inputs)
    conf = args.conf
    if conf in confs:
        conf = {**confs[conf], "model": dict(confs[conf]["model"]),
                "preprocessing": dict(confs[conf]["preprocessing"])}
        if args.max_keypoints is not None:
            conf["model"]["max_num_keypoints"] = args.max_keypoints
        if args.resize_max is not None:
            conf["preprocessing"]["resize_max"] = args.resize_max
    elif args.max_keypoints is not None or args.resize_max is not None:
        parser.error("--max_keypoints / --resize_max only apply to our own confs")
    return main(conf, args.image_dir, args.export_dir, args.as_half, args.image_list,
                args.feature_path, args.overwrite, args.device)


if __name__ == "__main__":
    cli()
