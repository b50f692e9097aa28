"""Run every benchmark in turn, each printing ours beside its anchor measured in the same run.

    python bench/run_all.py

Numbers depend on the machine's load: run on an otherwise idle machine to compare with the targets.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHES = [("frames.py", []), ("devices.py", []), ("render.py", []), ("markers.py", []), ("glenoid.py", ["--quick"]), ("gui.py", [])]


def main() -> int:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    failed = []
    for script, extra in BENCHES:
        print(f"\n=== bench/{script} ===", flush=True)
        rc = subprocess.call([sys.executable, str(HERE / script), *extra])
        if rc != 0:
            failed.append(script)
    if failed:
        print(f"\nfailed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
