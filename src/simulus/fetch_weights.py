"""``simulus fetch-weights``: download the pretrained weights of the tokenizer's
perceptual (LPIPS) loss.

Run once on a machine with internet access::

    simulus fetch-weights            # into the torch hub cache
    simulus fetch-weights --dir DIR  # or into DIR

It fetches

* the torchvision VGG16 ImageNet weights, ``vgg16-397923af.pth``
  (https://download.pytorch.org/models/vgg16-397923af.pth; the name's suffix is
  the first 8 hex digits of the file's SHA-256, which is checked), and
* the LPIPS v0.1 linear calibration layers for VGG, saved as
  ``lpips_vgg_v0.1.pth`` (upstream ``lpips/weights/v0.1/vgg.pth`` from the
  PerceptualSimilarity GitHub repository),

into ``~/.cache/torch/hub/checkpoints`` (``$TORCH_HOME/hub/checkpoints``) unless
``--dir`` says otherwise, then checks that both load into
:class:`simulus.nn.perceptual.LPIPS`. Files already present are kept (verified,
not downloaded again) unless ``--force``. For offline machines, copy the folder
and point ``$SIMULUS_WEIGHTS_DIR`` or the tokenizer's ``perceptual_weights_path``
at it. Only the standard library (urllib) is used for the download.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
import urllib.request
from pathlib import Path

from .nn.perceptual import (
    LPIPS,
    LPIPS_LIN_FILENAME,
    LPIPS_LIN_URL,
    VGG16_FILENAME,
    VGG16_URL,
    default_weights_dir,
)

# The torchvision file name embeds the first 8 hex digits of its SHA-256.
VGG16_SHA256_PREFIX = VGG16_FILENAME.rsplit("-", 1)[1].split(".")[0]


def download(url: str, dest: Path, timeout: float = 60.0) -> None:
    """Download ``url`` to ``dest`` atomically (temporary file, then rename)."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    print(f"downloading {url}\n         -> {dest}")
    fd, tmp_name = tempfile.mkstemp(dir=dest.parent, prefix=dest.name + ".", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as out, urllib.request.urlopen(url, timeout=timeout) as response:
            total = int(response.headers.get("Content-Length") or 0)
            done = 0
            while chunk := response.read(1 << 20):
                out.write(chunk)
                done += len(chunk)
                if total:
                    print(f"\r  {done / 2**20:7.1f} / {total / 2**20:.1f} MiB", end="", flush=True)
            print()
        os.replace(tmp_name, dest)
    except BaseException:
        _remove_partial(tmp_name)
        raise


def _remove_partial(path: str) -> None:
    """Remove a partial download, ignoring a file that is already gone."""
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def sha256_of(path: Path) -> str:
    """Hex SHA-256 digest of a file."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def verify(folder: Path) -> LPIPS:
    """Check the VGG16 hash prefix and that both files load into :class:`LPIPS`."""
    vgg = folder / VGG16_FILENAME
    digest = sha256_of(vgg)
    if not digest.startswith(VGG16_SHA256_PREFIX):
        raise RuntimeError(f"{vgg}: SHA-256 {digest[:16]}... does not start with {VGG16_SHA256_PREFIX}; delete it and retry")
    return LPIPS.from_pretrained(folder)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="simulus fetch-weights",
                                     description="Download the VGG16 and LPIPS weights of the perceptual loss.")
    parser.add_argument("--dir", type=Path, default=None, help=f"target folder (default: {default_weights_dir()})")
    parser.add_argument("--force", action="store_true", help="download again even if the files exist")
    args = parser.parse_args(argv)
    folder: Path = (args.dir or default_weights_dir()).expanduser()

    for url, name in ((VGG16_URL, VGG16_FILENAME), (LPIPS_LIN_URL, LPIPS_LIN_FILENAME)):
        dest = folder / name
        if dest.is_file() and not args.force:
            print(f"present: {dest}")
            continue
        download(url, dest)

    verify(folder)
    print(f"OK: LPIPS weights load from {folder}")
    if args.dir is not None:
        print(f"point the tokenizer at them with SIMULUS_WEIGHTS_DIR={folder} or perceptual_weights_path: {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
