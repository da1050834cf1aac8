#!/usr/bin/env python
"""Same as ``simulus fetch-weights`` (kept for older instructions): see simulus/fetch_weights.py."""

import sys

from simulus.fetch_weights import main

if __name__ == "__main__":
    sys.exit(main())
