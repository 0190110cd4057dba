"""The golden numbers of the smoke run: M's test loss of every task after every epoch, per
replication and condition, and the scorecard's estimates and CIs, pinned in
`tests/golden/smoke.json` so that a change to the numbers fails `tests/test_golden.py` even
where every run of a test session changes alike.

    make golden WHY="..."        # = python tests/golden_smoke.py --why "..." [--from RUN_DIR]

regenerates the file from a fresh smoke run (or from RUN_DIR's metrics.json), recording why;
commit it with a message that says why the numbers moved.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

GOLDEN = Path(__file__).parent / "golden" / "smoke.json"
RTOL, ATOL = 1e-5, 1e-6
"""The tolerance: the smoke run's numbers on the Intel and the AMD CPU differ by about 5e-7
(float32 either way); a change of the maths moves them by far more."""


def pinned(metrics: dict) -> dict:
    """What the golden file pins of a run's metrics.json."""
    return {
        "test_loss": [rep["test_loss"] for rep in metrics["replications"]],
        "scorecard": [
            {"claim": row["claim"], "estimate": row["estimate"], "ci95": row["ci95"]}
            for row in metrics["scorecard"]
        ],
    }


def _smoke_metrics(source: Path | None) -> dict:
    if source is not None:
        return json.loads((source / "metrics.json").read_text())
    with tempfile.TemporaryDirectory() as tmp:
        argv = [sys.executable, "-m", "wmjax.run", "--preset", "smoke", "--no-progress"]
        argv += ["--out", f"{tmp}/run", "--data-dir", f"{tmp}/data"]
        env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
        subprocess.run(argv, check=True, env=env)
        return json.loads(Path(tmp, "run", "metrics.json").read_text())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--why", required=True, help="why the numbers moved (kept in the file)")
    parser.add_argument("--from", dest="source", type=Path, help="a finished smoke run directory")
    args = parser.parse_args()
    if not args.why.strip():
        parser.error('--why is empty: say why the numbers moved (make golden WHY="...")')
    payload = {"why": args.why, **pinned(_smoke_metrics(args.source))}
    GOLDEN.parent.mkdir(exist_ok=True)
    GOLDEN.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"wrote {GOLDEN}: commit it, saying why the numbers moved")
    return 0


if __name__ == "__main__":
    sys.exit(main())
