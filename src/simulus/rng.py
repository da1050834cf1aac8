"""Every random-number generator of the process, saved and restored for exact resume.

``seed_everything`` re-seeds the global generators when a run resumes; without
these states the resumed run would draw other dropout masks, other action
samples and other evaluation episodes than the uninterrupted one."""

from __future__ import annotations

import random

import numpy as np
import torch

from .envs.state import decode_plain, encode_plain


def capture_rng() -> dict:
    """torch (CPU, and CUDA when in use), numpy's global and Python's ``random`` states."""
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() and torch.cuda.is_initialized() else None
    return {"torch": torch.get_rng_state(), "cuda": cuda, "numpy": encode_plain(np.random.get_state()),
            "python": encode_plain(random.getstate())}


def restore_rng(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        saved = state["cuda"]
        if len(saved) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(saved)
    np.random.set_state(decode_plain(state["numpy"]))
    random.setstate(decode_plain(state["python"]))
