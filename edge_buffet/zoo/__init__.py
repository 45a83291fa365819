"""The detector zoo: models (:mod:`~edge_buffet.zoo.models`), their training
(:mod:`~edge_buffet.zoo.train`) and ONNX export with its parity check
(:mod:`~edge_buffet.zoo.export`); extra ``train`` (torch, torchvision, timm). Offline only:
the device runs the exported ONNX models."""
