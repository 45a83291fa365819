"""Stands in for torch in tests that prove the runtime never imports it."""

raise ImportError("torch blocked: the runtime must not import torch")
