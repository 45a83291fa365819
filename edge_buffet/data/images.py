"""A handful of real frames from whatever the user points at (for calibration)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from edge_buffet.core.errors import InputError
from edge_buffet.data.types import read_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg")


def load_frames(
    source: str | Path, limit: int = 16, modality: str = "rgb"
) -> list[npt.NDArray[np.uint8]]:
    """Up to ``limit`` RGB frames (H x W x 3 uint8), evenly spread over the source.

    ``source``: an image file, a folder of images (sorted by name, searched recursively),
    a video file, a COCO-style video JSON (frames of ``modality``) or a KITTI tracking
    root (``image_02``).
    """
    if limit < 1:
        raise InputError(f"frame limit must be >= 1, got {limit}")
    path = Path(source)
    if not path.exists():
        raise InputError(f"input frames not found: {source}")
    if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
        return [read_image(path)]
    if path.is_file() and path.suffix.lower() == ".json":
        from edge_buffet.data.coco import read_coco_dataset

        files = [
            f.image_paths[modality]
            for f in read_coco_dataset(path).frames()
            if f.has_image(modality)
        ]
        return [read_image(p) for p in _spread(files, limit)]
    if path.is_file():
        return _video_frames(path, limit)
    root = path / "image_02" if (path / "image_02").is_dir() else path
    files = sorted(_images_under(root))
    if not files:
        raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) under {path}")
    return [read_image(p) for p in _spread(files, limit)]


#: the most folder entries a search for images looks at (``--inputs /`` is a mistake)
MAX_SCAN = 200_000


def _images_under(root: Path) -> list[Path]:
    """The image files under ``root`` (recursively, symbolic links to folders not
    followed); looking at more than :data:`MAX_SCAN` entries is a one-line error."""
    import os

    found, seen = [], 0
    for folder, dirs, names in os.walk(root):
        seen += len(dirs) + len(names)
        if seen > MAX_SCAN:
            raise InputError(
                f"more than {MAX_SCAN:,} files and folders under {root}: point at the folder "
                "that holds the images"
            )
        found += [Path(folder, n) for n in names if Path(n).suffix.lower() in IMAGE_SUFFIXES]
    return found


def _spread(items: list[Path], limit: int) -> list[Path]:
    if len(items) <= limit:
        return items
    idx = np.linspace(0, len(items) - 1, limit).round().astype(int)
    return [items[i] for i in idx]


def _video_frames(path: Path, limit: int) -> list[npt.NDArray[np.uint8]]:
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"cannot open {path} as a video (OpenCV could not read it)")
    frames: list[npt.NDArray[np.uint8]] = []
    try:
        while len(frames) < limit:
            ok, bgr = cap.read()
            if not ok:
                break
            frames.append(np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
    finally:
        cap.release()
    if not frames:
        raise InputError(f"video {path} has no readable frames")
    return frames
