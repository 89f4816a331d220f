"""What a process killed outright loses of its recording, in seconds: a child writes 200 Hz States
through a Recorder with the settings of a twin's recording (64 KiB chunks, a flush at least every
``--interval`` seconds) and is SIGKILLed at a random moment 2 to 4 s in; the loss is the time from
the write of the first State missing from the .part to the kill (0 when none is missing).

The design's promise (docs/design.md, Recordings): at most the last flush interval. The test suite
holds the rule behind it on a clock it drives (tests/test_recording.py); this measures how it comes
out on the machine's own clock, with its load. Prints each kill's loss, then the median, p95 and
maximum over --runs kills and their ratio to the interval.
Usage: python bench/recording_flush.py [--runs N] [--interval S]
"""

from __future__ import annotations

import argparse
import os
import platform
import random
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from twin.recording import read_recording  # noqa: E402

CHILD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from twin.recording import Recorder
    path, log, interval = Path(sys.argv[1]), open(sys.argv[2], "w"), float(sys.argv[3])
    rec = Recorder(path, {"name": "killed"}, flush_interval_s=interval)
    t0 = time.monotonic()
    k = 0
    while True:
        rec.write("nanowire/twin0/state", {"step": k, "t_s": 0.005 * k, "x_m": [0.0, 1e-6],
                  "y_m": [0.0, 0.0], "theta_rad": [0.0, 0.1],
                  "field_V_per_m": [[0.0, 0.0], [1.0, 1.0]]})
        log.write(f"{k} {time.monotonic()}\\n")
        log.flush()
        k += 1
        delay = t0 + 0.005 * k - time.monotonic()
        if delay > 0:
            time.sleep(delay)
""")


def one_kill(tmp: Path, interval: float, after_s: float) -> tuple[float, int, int]:
    """(seconds lost, states written, states on disk) of one child killed after_s into its run."""
    path, log = tmp / "killed.mcap", tmp / "steps.log"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(log), str(interval)], env=env)
    try:
        while not (log.exists() and log.read_text()):
            if child.poll() is not None:
                raise SystemExit("the child ended before writing")
            time.sleep(0.01)
        time.sleep(after_s)
        killed_at = time.monotonic()
        child.send_signal(signal.SIGKILL)
        child.wait()
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    written = [(int(k), float(t)) for k, t in (line.split() for line in log.read_text().splitlines()
                                               if len(line.split()) == 2)]  # fmt: skip
    on_disk = len(read_recording(Path(str(path) + ".part")).states())
    lost = [t for k, t in written if k >= on_disk]
    return (killed_at - lost[0] if lost else 0.0), len(written), on_disk


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--interval", type=float, default=1.0, help="the Recorder's flush_interval_s")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    print(f"{platform.node()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; "
          f"flush interval {args.interval:g} s, {args.runs} kills")  # fmt: skip
    losses = []
    for i in range(args.runs):
        with tempfile.TemporaryDirectory() as d:
            after = rng.uniform(2.0, 4.0)
            loss, written, on_disk = one_kill(Path(d), args.interval, after)
        losses.append(loss)
        print(f"kill {i + 1}: at {after:.2f} s, {on_disk} of {written} states on disk, lost {loss:.3f} s")
    a = np.array(losses)
    med, p95, mx = np.median(a), np.percentile(a, 95), a.max()
    print(f"lost: median {med:.3f} s, p95 {p95:.3f} s, max {mx:.3f} s "
          f"({med / args.interval:.2f} / {p95 / args.interval:.2f} / {mx / args.interval:.2f} x the interval)")


if __name__ == "__main__":
    main()
