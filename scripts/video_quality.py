"""How well the dot extractor does on the rendered footage fixture (tests/blender/footage.py).

    .venv/bin/python scripts/video_quality.py [--variant noisy_h264] [--json]

Per variant: dots found on the neutral frame (matched / visible), false markers (and how many lie
off the face), samples on the wrong dot (> 3 px off while visible; and tracks affected), visible
samples missed outside blurred frames, median and p95 error of the right samples. The first run
renders the footage into .cache/footage/ (about a minute and a half).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests" / "blender")]

import footage  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", choices=footage.VARIANTS, action="append", help="(repeatable) default: all")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON too")
    args = ap.parse_args(argv)
    rows = []
    for v in args.variant or footage.VARIANTS:
        rows.append(footage.measure(v))
        print(f"  {v}: done", file=sys.stderr, flush=True)
    print(footage.TABLE_HEAD)
    for r in rows:
        print(footage.table_row(r))
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
