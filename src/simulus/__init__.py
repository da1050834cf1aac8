"""Simulus: a token-based world-model agent on PyTorch Lightning."""

__version__ = "0.1.0"
