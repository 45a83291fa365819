"""Training and export of detectors (extra ``train``: torch, torchvision, timm)."""
