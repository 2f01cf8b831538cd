"""The real-time benchmark (``torchhand bench``): its code is ``torchhand/bench.py``, so that an installed
package runs it too; this script is the same program for a clone.

    python benchmarks/bench_tracker.py [--smoke | --quick] [--frames 30] [--long 1000] --json out.json --markdown out.md
"""
import sys
from pathlib import Path

# the clone this script sits in, ahead of whichever torchhand the environment holds
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchhand.bench import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
