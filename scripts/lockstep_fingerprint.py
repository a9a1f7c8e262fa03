"""Fingerprint every experiment's lockstep run: telemetry.csv and summary.json, wall-clock fields left out.

Used to show that a change is behaviour-neutral: run it before and after and diff the output.

    git worktree add /tmp/before OLD_COMMIT
    PYTHONPATH=/tmp/before .venv/bin/python scripts/lockstep_fingerprint.py --root /tmp/before > before.txt
    .venv/bin/python scripts/lockstep_fingerprint.py > after.txt
    diff before.txt after.txt && echo identical

`--skip whole_run --skip safety.end_reason` leaves out summary keys that a later change added, so the
rest can still be compared with an older run.

The only columns/keys dropped are the ones that measure the host's clock in a lockstep run
(`compute_us` per cycle, `timing.compute_us` in the summary); every other byte is hashed.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WALL_CLOCK_COLUMNS = {"compute_us"}


def _telemetry_digest(path: Path) -> tuple[str, int]:
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    keep = [i for i, name in enumerate(header) if name not in WALL_CLOCK_COLUMNS]
    out = io.StringIO()
    w = csv.writer(out)
    for row in rows:
        w.writerow([row[i] for i in keep])
    return hashlib.sha256(out.getvalue().encode()).hexdigest()[:16], len(rows) - 1


SKIP: list[str] = []  # --skip KEY (dotted, repeatable): summary keys a later change added, left out of the hash


def _summary_digest(path: Path) -> str:
    summary = json.loads(path.read_text())
    summary.get("timing", {}).pop("compute_us", None)
    for dotted in SKIP:
        *parents, last = dotted.split(".")
        node = summary
        for key in parents:
            node = node.get(key, {})
        node.pop(last, None)
    # the experiment's path names the checkout's folder: compare it relative to the checkout
    summary["experiment"] = str(Path(summary["experiment"]).resolve().relative_to(ROOT))
    return hashlib.sha256(json.dumps(summary, sort_keys=True).encode()).hexdigest()[:16]


def main() -> int:
    global ROOT
    args = sys.argv[1:]
    while args:
        if args[0] == "--root" and len(args) > 1:  # another checkout (its modules first on PYTHONPATH)
            ROOT = Path(args[1]).resolve()
        elif args[0] == "--skip" and len(args) > 1:
            SKIP.append(args[1])
        else:
            raise SystemExit(f"usage: {sys.argv[0]} [--root CHECKOUT] [--skip SUMMARY.KEY ...]")
        args = args[2:]
    experiments = sorted((ROOT / "config" / "experiments").glob("*.yaml"))
    failed = 0
    with tempfile.TemporaryDirectory() as tmp:
        for exp in experiments:
            out = Path(tmp) / exp.stem
            proc = subprocess.run(
                [sys.executable, "-m", "rtcontrol.cli", "run", "--sim", "--lockstep", "--json", "--out", str(out),
                 str(exp)],
                capture_output=True, text=True, cwd=ROOT,
            )
            folders = [p for p in out.glob("*") if p.is_dir()] if out.exists() else []
            if proc.returncode != 0 or len(folders) != 1:
                print(f"{exp.name}: run failed (exit {proc.returncode}): {proc.stderr.strip()[-300:]}")
                failed += 1
                continue
            run = folders[0]
            tel, rows = _telemetry_digest(run / "telemetry.csv")
            print(f"{exp.name}: telemetry {tel} ({rows} rows) summary {_summary_digest(run / 'summary.json')}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
