"""Lockstep steps per second over Zenoh, side by side with in-process stepping and a Zenoh
ping-pong round trip between two processes; with recording off and on.

Trivial controller ("zero") in a separate process, the 2 x 3 array with one wire, dt 0.1 s.
Prints medians over several runs, open and secure mode side by side. Goals: lockstep at least 50 % of
the ping-pong floor; recording and secure mode each cost at most 10 %. Recording is measured with the
Foxglove scene channels (the default) and without them (--no-scene).
Usage: python bench/bus_lockstep.py [--steps N] [--runs R]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nanowire_core.bus import free_port, loopback_endpoint, open_session  # noqa: E402

ENV = dict(os.environ, PYTHONUNBUFFERED="1")
CLI = [sys.executable, "-m", "twin.cli"]

PONG = """
import sys, time
from nanowire_core.bus import open_session
with open_session(connect=[sys.argv[1]]) as s:
    pub = s.declare_publisher("bench/pong")
    sub = s.declare_subscriber("bench/ping", lambda sample: pub.put(sample.payload))
    time.sleep(float(sys.argv[2]))
"""


def ping_pong_us(n: int) -> float:
    """Median round trip of a State-sized JSON payload between two processes, us."""
    ep = loopback_endpoint(free_port())
    with open_session(listen=[ep]) as s:
        q: queue.SimpleQueue = queue.SimpleQueue()
        sub = s.declare_subscriber("bench/pong", lambda sample: q.put(1))
        pub = s.declare_publisher("bench/ping")
        pong = subprocess.Popen([sys.executable, "-c", PONG, ep, "60"], env=ENV)
        payload = json.dumps({"step": 1, "t_s": 0.1, "x_m": [1e-4], "y_m": [1e-4], "theta_rad": [0.5],
                              "field_V_per_m": [[1e4, 2e4]]}).encode()  # fmt: skip
        try:
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:  # wait until the peer answers
                pub.put(payload)
                try:
                    q.get(timeout=0.2)
                    break
                except queue.Empty:
                    pass
            rtts = []
            for _ in range(n):
                t = time.perf_counter()
                pub.put(payload)
                q.get(timeout=5)
                rtts.append(time.perf_counter() - t)
        finally:
            pong.kill()
            pong.wait()
            sub.undeclare()
    return float(np.median(rtts) * 1e6)


def in_process_rate(steps: int) -> float:
    from twin.inprocess import run_in_process
    from nanowire_core.scenario import load_scenario

    scenario = load_scenario("one-wire")
    t = time.perf_counter()
    result = run_in_process(scenario, "zero", max_steps=steps)
    return result.summary.steps / (time.perf_counter() - t)


def bus_rate(steps: int, record: Path | None, secure_dir: Path | None = None, extra: tuple[str, ...] = ()) -> float:
    """Steady lockstep rate seen by a subscriber, from step 200 to the last step; open mode, or
    secure mode (credentials and access rules) with the configurations in secure_dir."""
    port = free_port()
    ep = loopback_endpoint(port)
    if secure_dir is not None:
        from twin.secure import config_file, init

        init(secure_dir, controllers=["zero"], listen=ep)
        bus = ["--secure", str(secure_dir)]
        watch = {"config_file": config_file(secure_dir, "observer")}
    else:
        bus, watch = ["--listen", ep], {"connect": [ep]}
    twin = subprocess.Popen(CLI + ["serve", "one-wire", *bus, "--controller", "zero", "--max-steps", str(steps),
                                   "--json", *extra] + (["--record", str(record)] if record else ["--no-record"]),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV)  # fmt: skip
    arrivals: list[float] = []  # one State per step, in order: the n-th arrival is step n
    while True:  # the twin listens before anyone connects
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            break
        except OSError:
            time.sleep(0.05)
    with open_session(**watch) as s:
        # The observer does as little as it can: a third busy process on two cores would slow the loop.
        sub = s.declare_subscriber("nanowire/twin0/state", lambda sample: arrivals.append(time.perf_counter()))
        while not any(r.ok for r in s.liveliness().get("nanowire/twin0/alive/twin", timeout=1.0)):
            time.sleep(0.05)  # subscribed and the twin is up: now the controller may start
        ctrl = subprocess.Popen(CLI + ["controller", "--controller", "zero", "--once",
                                       *(bus if secure_dir else ["--connect", ep])], env=ENV)  # fmt: skip
        twin.communicate(timeout=600)
        sub.undeclare()
    ctrl.wait(timeout=30)
    first, last = 200, len(arrivals) - 1
    return (last - first) / (arrivals[last] - arrivals[first])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    from plant_fmu.build import cached_fmu
    from nanowire_core.scenario import load_scenario

    cached_fmu(load_scenario("one-wire").structure)
    rtt, inproc, bus, bus_rec, bus_plain, bus_sec = [], [], [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.runs):  # interleaved, so drifts of the machine hit all alike
            rtt.append(ping_pong_us(2000))
            inproc.append(in_process_rate(args.steps))
            bus.append(bus_rate(args.steps, None))
            bus_rec.append(bus_rate(args.steps, Path(tmp) / f"r{r}.mcap"))
            bus_plain.append(bus_rate(args.steps, Path(tmp) / f"p{r}.mcap", extra=("--no-scene",)))
            bus_sec.append(bus_rate(args.steps, None, Path(tmp) / f"secure{r}"))
            print(f"run {r + 1}: rtt {rtt[-1]:.0f} us, in-process {inproc[-1]:,.0f}/s, bus {bus[-1]:,.0f}/s, "
                  f"bus+record {bus_rec[-1]:,.0f}/s, without scene {bus_plain[-1]:,.0f}/s, secure {bus_sec[-1]:,.0f}/s", file=sys.stderr)  # fmt: skip
    med = {k: float(np.median(v)) for k, v in
           {"rtt": rtt, "inproc": inproc, "bus": bus, "bus_rec": bus_rec, "bus_plain": bus_plain,
            "bus_sec": bus_sec}.items()}  # fmt: skip
    floor = 1e6 / med["rtt"]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    print(f"one wire, 2 x 3 array, trivial controller in its own process, {args.steps} steps x {args.runs} runs")
    print(f"zenoh ping-pong round trip (median):  {med['rtt']:.0f} us  -> floor {floor:,.0f} steps/s")
    print(f"in-process stepping:                  {med['inproc']:,.0f} steps/s")
    print(f"lockstep over zenoh, open mode:       {med['bus']:,.0f} steps/s  = {med['bus'] / floor:.0%} of the floor "
          f"(goal >= 50 %)")
    print(f"lockstep, open mode, recording:       {med['bus_rec']:,.0f} steps/s  -> recording costs "
          f"{100 * (1 - med['bus_rec'] / med['bus']):.1f} % (goal <= 10 %)")
    print(f"  of which the Foxglove scene:        {med['bus_plain']:,.0f} steps/s recording without it -> the scene "
          f"costs {100 * (1 - med['bus_rec'] / med['bus_plain']):.1f} %")
    print(f"lockstep, secure mode:                {med['bus_sec']:,.0f} steps/s  -> secure mode costs "
          f"{100 * (1 - med['bus_sec'] / med['bus']):.1f} % (goal <= 10 %)")
    print(f"bus / in-process: {med['bus'] / med['inproc']:.2f}")

if __name__ == "__main__":
    main()
