"""Steps per second and recording growth of a lockstep run, quiet and under a flood, side by side
in one run: a standby controller (alive: its liveliness token is declared before the quiet rate is
measured) flooding 52 KB Diagnostics on its own key (an estimate of 360 wires: well formed, over
the 32 KiB limit, so the few its budget lets through are refused and recorded bounded), the same
under a name no liveliness token announces ("invented-name"), and wrong-step Commands on the
active controller's key, alone ("active-key-commands": the twin keeps the only controller it has)
and with a standby and failover ("active-key-failover": the twin fails the flooded controller over
to the `independent` standby and stops hearing its key; the rate under attack is then the standby's,
so the row's ratio is against the standby's own rate, measured after the flood, in the same run;
"unheard-failover" is its floor: the standby driving, the same flood on a key nobody hears).
Open mode (the run thread's budgets are the same in secure mode; access control only decides who
may put where, and in secure mode only the active controller itself may put on its key).

Twin and the `zero` controller are real processes on loopback; the flood comes from this process.
Prints, per attack, the median over --runs (every attack once a round) of the quiet rate, the
rate under attack, their ratio, and the recording's growth per second during the attack, and how
often the twin muted a subscriber (`diagnostics_muted` events in the run), and the twin's CPU
time per step quiet and attacked: the share of the twin's own work, which the load of a shared
machine does not inflate as it does the rates. The same flood on a key nobody
subscribes to ("unheard-key", and "unheard-commands" for the commands' flood) measures what the
attacker's own work costs a run it shares two cores with: no defence in the twin can do better
than that ratio. Goals (issue: abuse by peers with
credentials): >= 0.8 x the quiet rate, recording growth <= 1 MB/s.
Usage: python bench/abuse.py [--runs R] [--seconds S]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from busutil import StateWatcher, client_session, start_controller, start_twin, stop_all  # noqa: E402
from nanowire_core.messages import encode_command, encode_json  # noqa: E402
from nanowire_core.scenario import load_scenario  # noqa: E402
from nanowire_core.bus import Keys  # noqa: E402
from twin.client import ask  # noqa: E402
from twin.recording import read_recording  # noqa: E402


def _diagnostics(name: str, n: int) -> bytes:
    """Well-formed Diagnostics with an estimate of n wires (360: 52 KB)."""
    per_wire = [0.123456789012345] * n
    est = {k: per_wire for k in ("zeta_par", "zeta_perp", "epsilon", "kappa", "zeta_par_std", "zeta_perp_std",
                                 "epsilon_std", "kappa_std")}  # fmt: skip
    return encode_json({"controller": name, "step": 1, "solve_time_s": 0.001, "cost": None, "status": "ok",
                        "fallback": False, "worker_restarts": 0, "estimate": {"updates": 1, **est}})  # fmt: skip


def _flood(session, key: str, payloads, rate: float, stop: threading.Event) -> None:
    pub = session.declare_publisher(key)
    gap, t_next, i = 1.0 / rate, time.perf_counter(), 0
    while not stop.is_set():
        pub.put(payloads(i))
        i += 1
        t_next += gap
        delay = t_next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        elif delay < -0.1:  # behind: do not burst to catch up
            t_next = time.perf_counter()


TICK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    """CPU seconds a process used so far (Linux): what a flood costs it, which a loaded machine
    does not inflate as it does the rates."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def _wait_alive(session, name: str, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        for reply in session.get("nanowire/twin0/control", timeout=3.0):
            if reply.ok is not None and name in json.loads(reply.ok.payload.to_bytes()).get("alive", []):
                return
        if time.monotonic() > deadline:
            raise TimeoutError(f"{name} never came alive")
        time.sleep(0.2)


def _rate(watcher: StateWatcher, seconds: float, pid: int) -> tuple[float, float]:
    """Steps per second over seconds, and the twin's CPU seconds per step meanwhile."""
    a, c = watcher.last_step, _cpu_s(pid)
    time.sleep(seconds)
    steps = watcher.last_step - a
    return steps / seconds, (_cpu_s(pid) - c) / max(steps, 1)


def one(attack: str, seconds: float) -> tuple[float, float, float, int, float, float]:
    tmp = Path(tempfile.mkdtemp())
    rec = tmp / "run.mcap"
    failover = attack in ("active-key-failover", "unheard-failover")
    standby = ("--controller", "independent", "--failover") if failover else ()
    scenario = "one-wire"
    if failover:  # with noise and a tolerance no run reaches: the standby, which steers, must not end the run
        sc = load_scenario("one-wire").with_changes(name="endless-one-wire", run={"tolerance_um": 1e-9, "noise": True})
        scenario = tmp / "endless.toml"
        scenario.write_text(sc.to_toml())
    twin, endpoint = start_twin(str(scenario), "--max-steps", "10000000", "--controller", "zero", *standby, record=rec)
    ctrl = start_controller("zero", endpoint)
    others = [start_controller("independent", endpoint)] if failover else []
    stop = threading.Event()
    try:
        with client_session(endpoint) as s:
            if attack == "standby-diagnostics":  # a standby that is alive, as a controller is
                token = s.liveliness().declare_token("nanowire/twin0/alive/controller/other")
            w = StateWatcher(s, n_wires=1)
            if failover:
                _wait_alive(s, "independent")
            w.wait_step(200, timeout_s=120)
            if attack == "unheard-failover":  # the standby drives from the start: its own floor
                reply = ask(s, Keys("twin0").select, '{"select": "independent"}', 10.0)
                assert reply.get("ok"), reply
                w.wait_step(w.last_step + 200, timeout_s=120)
            quiet, quiet_cpu = _rate(w, seconds, twin.pid)
            part = rec.with_name(rec.name + ".part")
            blob = _diagnostics("other", 360)
            if attack == "standby-diagnostics":
                target = (s, "nanowire/twin0/diagnostics/other", lambda i: blob, 6000.0, stop)
            elif attack == "invented-name":
                invented = _diagnostics("intruder", 360)
                target = (s, "nanowire/twin0/diagnostics/intruder", lambda i: invented, 6000.0, stop)
            elif attack == "unheard-key":  # the same flood on a key nobody subscribes to: the
                # attacker's own cost on a machine it shares with the run, the floor of every ratio
                target = (s, "nanowire/elsewhere/diagnostics/other", lambda i: blob, 6000.0, stop)
            elif attack in ("unheard-commands", "unheard-failover"):  # the same for the active key's flood
                target = (s, "nanowire/elsewhere/command/zero",
                          lambda i: encode_command("zero", 10**9 + i, np.zeros(6)), 20000.0, stop)
            else:  # active-key-commands, active-key-failover
                target = (s, "nanowire/twin0/command/zero",
                          lambda i: encode_command("zero", 10**9 + i, np.zeros(6)), 20000.0, stop)
            th = threading.Thread(target=_flood, args=target, daemon=True)
            th.start()
            time.sleep(0.5)
            t0, s0 = time.monotonic(), part.stat().st_size
            attacked, attacked_cpu = _rate(w, seconds, twin.pid)
            growth = (part.stat().st_size - s0) / (time.monotonic() - t0) / 1e6
            stop.set()
            th.join(5)
            if attack == "active-key-failover":  # the standby's own rate, now that it drives: the quiet one
                time.sleep(0.5)
                quiet, quiet_cpu = _rate(w, seconds, twin.pid)
            w.close()
            if attack == "standby-diagnostics":
                token.undeclare()
    finally:
        stop_all(twin, ctrl, *others)
    muted = sum(e["kind"] in ("diagnostics_muted", "commands_muted") for e in read_recording(rec).events())
    return quiet, attacked, growth, muted, quiet_cpu * 1e6, attacked_cpu * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--attack", choices=["standby-diagnostics", "invented-name", "active-key-commands",
                                         "active-key-failover", "unheard-key", "unheard-commands",
                                         "unheard-failover"],
                    action="append")  # fmt: skip
    args = ap.parse_args()
    print(f"{os.cpu_count()} cores, {platform.machine()}, python {platform.python_version()}")
    print(f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    attacks = args.attack or ["unheard-key", "standby-diagnostics", "invented-name", "unheard-commands",
                              "active-key-commands", "unheard-failover", "active-key-failover"]  # fmt: skip
    # every attack once a round, so that a load that changes meanwhile falls on all of them alike
    results: dict[str, list] = {attack: [] for attack in attacks}
    for _ in range(args.runs):
        for attack in attacks:
            results[attack].append(one(attack, args.seconds))
    for attack in attacks:
        rows = np.array(results[attack])
        q, a, g, m, qc, ac = np.median(rows, axis=0)
        ratio = np.median(rows[:, 1] / rows[:, 0])
        print(f"{attack:22s} quiet {q:7.0f} steps/s  attacked {a:7.0f} steps/s  ratio {ratio:4.2f} "
              f"(runs {', '.join(f'{r:.2f}' for r in rows[:, 1] / rows[:, 0])})  recording +{g:.2f} MB/s  "
              f"muted {m:.0f} times  twin CPU a step {qc:.0f} us quiet, {ac:.0f} us attacked")
    print(f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
