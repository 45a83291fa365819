"""Datasets: sequences of frames with ground truth and images per modality.

Readers: :mod:`edge_buffet.data.kitti` (KITTI tracking layout, with recorded
detections) and :mod:`edge_buffet.data.coco` (COCO-style video JSON + image folder).
"""

from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence

__all__ = ["Dataset", "Frame", "PredictionSet", "Sequence"]
