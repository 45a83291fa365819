"""Frames, sequences and datasets.

A :class:`Frame` knows its sequence, index, timestamp, ground truth and where its image
of each modality lives; images are read only when asked for (:meth:`Frame.image`),
so a 10k-frame dataset costs little memory until it is used.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import Detections, GroundTruth
from edge_buffet.core.errors import InputError, suggest

#: the image size assumed for a sequence that records none and has no boxes to bound it
#: (KITTI's 1242 x 375, the data set the recorded outputs come from)
FALLBACK_IMAGE_SIZE = (1242.0, 375.0)
#: the side of the paper's state image (84 x 84, as in DQN's Atari input)
OBS_SIZE = 84


@dataclass(frozen=True)
class SequenceInfo:
    """Where a sequence's frames sit in a prediction table, its fps and image size."""

    name: str
    fps: float
    start: int  # first row of the sequence in the table's frame arrays
    length: int
    width: int | None = None
    height: int | None = None

    @property
    def rows(self) -> range:
        return range(self.start, self.start + self.length)


@dataclass(frozen=True)
class DetectorInfo:
    """A prediction table's detector: its name and the modality it reads."""

    name: str
    modality: str


@dataclass(frozen=True)
class Frame:
    """One frame of a sequence."""

    sequence: str
    index: int
    timestamp: float
    gt: GroundTruth
    #: modality name -> image file (``rgb``, ``lidar``, ...); missing modalities are absent
    image_paths: Mapping[str, Path] = field(default_factory=dict)
    #: free-form per-frame tags (e.g. ``{"condition": "night"}``)
    tags: Mapping[str, Any] = field(default_factory=dict)

    @property
    def modalities(self) -> tuple[str, ...]:
        return tuple(self.image_paths)

    def has_image(self, modality: str = "rgb") -> bool:
        path = self.image_paths.get(modality)
        return path is not None and Path(path).is_file()

    def image(self, modality: str = "rgb") -> npt.NDArray[np.uint8]:
        """The frame's image of ``modality`` as H x W x 3 uint8, RGB channel order."""
        if modality not in self.image_paths:
            raise InputError(
                f"frame {self.sequence}/{self.index} has no {modality!r} image"
                f"{suggest(modality, self.image_paths)}"
            )
        return read_image(self.image_paths[modality])


def read_image(path: str | Path) -> npt.NDArray[np.uint8]:
    """Read an image file as H x W x 3 uint8 in RGB order (grey images are expanded)."""
    import cv2  # deferred: importing OpenCV costs ~100 ms and table code rarely needs it

    path = Path(path)
    if not path.is_file():
        raise InputError(f"image file not found: {path}")
    try:  # OpenCV refuses some files with an exception (a header claiming > 2**30 pixels)
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        reason = str(exc).strip().splitlines()[-1] if str(exc).strip() else "cv2.error"
        reason = reason.split("error:", 1)[-1].strip()  # without OpenCV's source file
        raise InputError(f"cannot read image {path} (OpenCV refused it: {reason})") from None
    if img is None or img.size == 0:
        raise InputError(f"cannot read image {path} (not an image OpenCV can decode)")
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img.astype(np.uint16) >> 8).astype(np.uint8)
        else:
            raise InputError(f"image {path} has unsupported pixel type {img.dtype}")
    channels = 1 if img.ndim == 2 else int(img.shape[2])
    if img.ndim == 2 or channels in (1, 2):  # grey, grey + alpha
        grey = img if img.ndim == 2 else img[:, :, 0]
        img = np.repeat(grey[:, :, None], 3, axis=2)
    elif channels == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif channels == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise InputError(f"image {path} has {channels} channels (1 to 4 are read)")
    return np.ascontiguousarray(img)


@dataclass(frozen=True)
class Sequence:
    """An ordered run of frames at a fixed frame rate (one episode for the agent)."""

    name: str
    fps: float
    frames: tuple[Frame, ...]
    width: int | None = None
    height: int | None = None

    def __post_init__(self) -> None:
        if not (self.fps > 0 and np.isfinite(self.fps)):
            raise InputError(
                f"sequence {self.name}: frame rate must be a positive number, got {self.fps}"
            )
        idx = [f.index for f in self.frames]
        if idx != sorted(idx) or len(set(idx)) != len(idx):
            raise InputError(f"sequence {self.name}: frame indices must be strictly increasing")

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    def __getitem__(self, i: int) -> Frame:
        return self.frames[i]


@dataclass(frozen=True)
class Dataset:
    """Sequences that share one class list."""

    classes: ClassList
    sequences: tuple[Sequence, ...]
    #: where it came from (e.g. ``kitti:/path``), for reports
    source: str = ""

    def __len__(self) -> int:
        return len(self.sequences)

    def __iter__(self) -> Iterator[Sequence]:
        return iter(self.sequences)

    @property
    def num_frames(self) -> int:
        return sum(len(s) for s in self.sequences)

    def sequence(self, name: str) -> Sequence:
        for s in self.sequences:
            if s.name == name:
                return s
        names = [s.name for s in self.sequences]
        raise InputError(
            f"no sequence {name!r} in {self.source or 'the dataset'}{suggest(name, names)}"
        )

    def frames(self) -> Iterator[Frame]:
        for s in self.sequences:
            yield from s.frames


@dataclass(frozen=True)
class PredictionSet:
    """One detector's predictions on a dataset, aligned with each sequence's frames."""

    detector: str
    modality: str
    #: sequence name -> one Detections per frame, in the sequence's frame order
    per_sequence: Mapping[str, tuple[Detections, ...]]

    def for_sequence(self, seq: Sequence) -> tuple[Detections, ...]:
        try:
            preds = self.per_sequence[seq.name]
        except KeyError:
            raise InputError(
                f"detector {self.detector!r} has no predictions for sequence {seq.name}"
            ) from None
        if len(preds) != len(seq):
            raise InputError(
                f"detector {self.detector!r}: {len(preds)} predictions for the {len(seq)} frames "
                f"of sequence {seq.name}"
            )
        return preds


def observation(rgb: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """The paper's state: the RGB frame downsampled to 84x84, uint8, channels first."""
    import cv2

    small = cv2.resize(rgb, (OBS_SIZE, OBS_SIZE), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(small.transpose(2, 0, 1))


def sharpness(rgb: npt.NDArray[np.uint8]) -> float:
    """The frame's focus measure: the variance of the Laplacian (the 3x3 kernel) of its
    grey image (the mean of the channels) at full resolution (Pech-Pacheco et al., "Diatom
    autofocusing in brightfield microscopy", ICPR 2000). It falls where the image loses
    fine detail (out of focus, drops or dirt on the glass, fog, motion blur) and rises
    with fine bright structure (rain streaks, sensor noise in the dark): things an 84x84
    observation averages away. An H x W x C or H x W image (uint8 for the fast path); a
    float >= 0. Measured on the frame as it is: a rescaled or recompressed frame (a JPEG
    of it) measures differently, so a policy should see frames as its table did."""
    import cv2

    img = np.asarray(rgb)
    if img.ndim not in (2, 3) or img.size == 0:
        raise InputError(f"sharpness needs an H x W or H x W x C image, got shape {img.shape}")
    channels = 1 if img.ndim == 2 else img.shape[2]
    if img.ndim == 2:
        total = img.astype(np.float32)
    elif img.dtype != np.uint8 or channels > 257:  # 16 bits would not hold the sum
        total = img.astype(np.float32).sum(axis=2)
    else:  # the channels' sum in 16 bits, then one float image: 16x faster than a float mean
        acc = img[..., 0].astype(np.uint16)
        for c in range(1, channels):
            acc += img[..., c]
        total = acc.astype(np.float32)
    _, sd = cv2.meanStdDev(cv2.Laplacian(total, cv2.CV_32F))
    return float(sd[0, 0]) ** 2 / channels**2  # the Laplacian of the mean: of the sum / C
