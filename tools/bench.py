#!/usr/bin/env python3
"""Benchmark every phase of the loop against native SUMO; prints JSON (see bridge/bench.py).

    python tools/bench.py [--quick] [--checkpoint PATH] [--threads N] [--out FILE]
"""

import sys

from bridge.bench import main

if __name__ == "__main__":
    sys.exit(main())
