"""MPC on the rig over the bus, a shadow beside it: for each case of a random family (drawn by seed;
the rig's truth 30 % off the nominal; camera 0.5 um / 3 degrees, one step late, 2 % lost; Brownian
motion) a ``twin rig`` (its own realtime clock, 10 steps/s), a ``twin controller --controller mpc``
and a ``twin shadow`` run as separate processes on loopback; prints whether every wire reached its
target, the steps, and the shadow's alarms and cost.

``--calibrate`` first runs the excitation plan (``twin calibrate --plan``) on the rig with the
``excitation`` controller, calibrates from the rig's recording (``twin calibrate``) and then runs the
MPC against the rig telling the calibrated scenario (what a lab does before a campaign);
``--both`` runs each case both ways, the nominal first.

Usage: python bench/rig_family.py [--cases 20] [--seed 0] [--jobs 3] [--calibrate | --both]
       [--latency 0] [--max-steps 3000] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nanowire_core.bus import free_port, loopback_endpoint  # noqa: E402
from nanowire_core.scenario import Scenario, dict_to_toml  # noqa: E402
from twin.sweep import Family, family_scenario  # noqa: E402

CAMERA = {"position_noise_um": 0.5, "heading_noise_deg": 3.0, "latency_steps": 1, "dropout": 0.02}
TRUTH_KEYS = ("zeta_par_V", "zeta_perp_V", "epsilon", "kappa")
ENV = dict(os.environ, PYTHONUNBUFFERED="1")
PLAN_STEPS = 300


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "twin.cli", *args]


def case_files(index: int, seed: int, folder: Path, max_steps: int, latency: int) -> tuple[Path, Path, dict]:
    """The nominal scenario the rig tells (its wires carry the nominal values) and the truth file
    (the family's wires), in folder; and the case as drawn."""
    fam = Family("rig-family", mismatch=0.3, noise=True, sensing=CAMERA, max_steps=max_steps)
    case = family_scenario(fam, index, seed)
    nominal = dict(case)
    wires = [dict(w) for w in case["wires"]]
    for k, values in case["nominal"].items():
        if k in TRUTH_KEYS:
            for w, v in zip(wires, values):
                w[k] = v
    nominal["wires"] = wires
    nominal["nominal"] = {}
    nominal["run"] = {**case["run"], "mode": "realtime"}
    sc = Scenario.from_dict(nominal)
    path = folder / f"case-{index}.toml"
    path.write_text(sc.to_toml())
    truth = folder / f"case-{index}-truth.toml"
    lines = []
    for w in case["wires"]:
        lines.append("[[wires]]")
        lines += [f"{k} = {w[k]!r}" for k in TRUTH_KEYS if k in w]
        lines.append("")
    lines += ["[amplifier]", f"latency_steps = {latency}", ""]
    truth.write_text("\n".join(lines))
    return path, truth, case


def _wait_listening(port: int, proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the rig exited with {proc.returncode}: {proc.stderr.read()[-2000:]}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"the rig did not listen on port {port} within {timeout_s} s")


def _last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                pass
    return {}


def on_rig(scenario: Path, truth: Path, controller: str, device: str, record: Path | None = None,
           shadow: bool = True, timeout_s: float = 1200.0) -> dict:  # fmt: skip
    """One run of scenario on a rig with the truth, the controller and (with shadow) a shadow as
    processes on loopback; the rig's summary and the shadow's. Each process's error stream goes to
    a log beside the scenario (a pipe nobody reads would stall a process that logs much)."""
    port = free_port()
    ep = loopback_endpoint(port)
    # a cold MPC compiles its problem first: on a loaded machine that took more than 300 s
    rig_cmd = cli("rig", str(scenario), "--truth", str(truth), "--device-id", device, "--listen", ep, "--json",
                  "--start-timeout", "900")  # fmt: skip
    if record is not None:
        rig_cmd += ["--record", str(record), "--force"]
    procs, logs = [], []

    def start(cmd: list[str], role: str, stdout=subprocess.DEVNULL) -> subprocess.Popen:
        log = open(scenario.with_name(f"{device}-{role}.log"), "w")
        logs.append(log)
        p = subprocess.Popen(cmd, stdout=stdout, stderr=log, text=True, env=ENV)
        procs.append(p)
        return p

    t0 = time.monotonic()
    try:
        rig = start(rig_cmd, "rig", subprocess.PIPE)
        _wait_listening(port, rig)
        sh = None
        if shadow:
            sh = start(cli("shadow", "--follow", device, "--shadow-id", f"s-{device}", "--connect", ep, "--once",
                           "--json"), "shadow", subprocess.PIPE)  # fmt: skip
            time.sleep(3.0)  # the shadow subscribed before the controller starts the run
        start(cli("controller", "--controller", controller, "--connect", ep, "--twin-id", device, "--once",
                  "--twin-timeout", "120"), "controller")  # fmt: skip
        out, _ = rig.communicate(timeout=timeout_s)
        summary = _last_json(out)
        if not summary:
            summary = {"error": f"the rig exited with {rig.returncode}: "
                       + scenario.with_name(f"{device}-rig.log").read_text()[-500:]}  # fmt: skip
        shadow_summary = {}
        if sh is not None:
            try:
                s_out, _ = sh.communicate(timeout=15)
            except subprocess.TimeoutExpired:  # it missed the finish: stopped, it still says what it did
                sh.terminate()
                s_out, _ = sh.communicate(timeout=30)
            shadow_summary = _last_json(s_out)
        return {"rig": summary, "shadow": shadow_summary, "wall_s": time.monotonic() - t0}
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        for log in logs:
            log.close()


def calibrated_control_scenario(nominal: Path, truth: Path, folder: Path, index: int) -> tuple[Path, dict]:
    """Run the excitation plan on the rig, calibrate from its recording, and write the case's
    scenario with the calibrated wires (the MPC's run settings kept)."""
    plan = folder / f"case-{index}-plan.toml"
    subprocess.run(cli("calibrate", "--plan", str(nominal), "-o", str(plan), "--steps", str(PLAN_STEPS), "--force"),
                   check=True, capture_output=True, env=ENV)  # fmt: skip
    record = folder / f"case-{index}-plan.mcap"
    run = on_rig(plan, truth, "excitation", f"rigp{index}", record=record, shadow=False)
    if not run["rig"].get("steps"):
        raise RuntimeError(f"the plan did not run: {run['rig'].get('error')}")
    cal = folder / f"case-{index}-calibrated.toml"
    out = subprocess.run(cli("calibrate", str(record), "-o", str(cal), "--force"), capture_output=True, text=True,
                         env=ENV)  # fmt: skip
    if out.returncode != 0:
        raise RuntimeError(f"calibration failed: {out.stderr[-1000:]}")
    told = Scenario.from_dict(__import__("tomllib").loads(nominal.read_text())).to_dict()
    calibrated = __import__("tomllib").loads(cal.read_text())
    d = {**calibrated, "controller": told["controller"], "run": told["run"], "name": told["name"] + "-calibrated"}
    path = folder / f"case-{index}-control-calibrated.toml"
    path.write_text(dict_to_toml(Scenario.from_dict(d).to_dict()))
    return path, {"plan_steps": run["rig"].get("steps"), "plan_wall_s": run["wall_s"]}


def run_case(index: int, seed: int, folder: Path, modes: list[str], max_steps: int, latency: int) -> dict:
    nominal, truth, case = case_files(index, seed, folder, max_steps, latency)
    row = {"case": index, "wires": len(case["wires"])}
    for mode in modes:
        try:
            scenario, extra = (nominal, {}) if mode == "nominal" else calibrated_control_scenario(
                nominal, truth, folder, index)  # fmt: skip
            r = on_rig(scenario, truth, "mpc", f"rig{index}{mode[0]}")
            row[mode] = {**r, **extra}
        except Exception as exc:  # one failed case is a row, not the end of the family
            row[mode] = {"rig": {"error": f"{type(exc).__name__}: {exc}"[:500]}, "shadow": {}, "wall_s": 0.0}
        print(f"case {index} {mode}: {json.dumps(_brief(row[mode]))}", file=sys.stderr, flush=True)
    return row


def _brief(r: dict) -> dict:
    rig, sh = r["rig"], r["shadow"]
    return {"success": rig.get("success"), "steps": rig.get("steps"), "max_err_um": rig.get("max_final_error_um"),
            "solve_ms": rig.get("solve_ms"), "alarms": sh.get("drift_alarms"),
            "shadow_cpu_ms": (sh.get("cpu_ms") or {}).get("median"), "backlog": sh.get("backlog_max"),
            "error": rig.get("error"), "wall_s": round(r["wall_s"], 1)}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=20)
    ap.add_argument("--first", type=int, default=0, help="index of the first case")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=3, help="cases run at once (they mostly wait for the rig's clock)")
    ap.add_argument("--calibrate", action="store_true", help="calibrate on the rig first, then control")
    ap.add_argument("--both", action="store_true", help="each case with the nominal scenario and calibrated")
    ap.add_argument("--latency", type=int, default=0, help="the rig's amplifier latency in steps")
    ap.add_argument("--max-steps", type=int, default=3000)
    ap.add_argument("--keep", metavar="DIR", help="keep the scenarios and recordings here")
    a = ap.parse_args()
    modes = ["nominal", "calibrated"] if a.both else (["calibrated"] if a.calibrate else ["nominal"])
    with tempfile.TemporaryDirectory(prefix="rig-family-") as tmp:
        folder = Path(a.keep or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        indices = range(a.first, a.first + a.cases)
        with ThreadPoolExecutor(a.jobs) as pool:
            rows = list(pool.map(lambda i: run_case(i, a.seed, folder, modes, a.max_steps, a.latency), indices))
    print(f"{platform.node()} {platform.machine()}: {a.cases} cases of the rig family (seed {a.seed}), "
          f"{a.jobs} at once, amplifier latency {a.latency}, max {a.max_steps} steps")  # fmt: skip
    for mode in modes:
        print(f"-- MPC told the {mode} scenario")
        print(f"{'case':>4} {'wires':>5} {'arrived':>7} {'steps':>5} {'max err um':>10} {'solve ms':>8} "
              f"{'alarms':>6} {'shadow ms':>9} {'backlog':>7}")  # fmt: skip
        for row in rows:
            b = _brief(row[mode])
            solve = (b["solve_ms"] or {}).get("median") if isinstance(b["solve_ms"], dict) else None
            print(f"{row['case']:>4} {row['wires']:>5} {str(b['success']):>7} {b['steps'] or '-':>5} "
                  f"{b['max_err_um'] if b['max_err_um'] is not None else '-':>10} "
                  f"{solve if solve is not None else '-':>8} {b['alarms'] if b['alarms'] is not None else '-':>6} "
                  f"{b['shadow_cpu_ms'] if b['shadow_cpu_ms'] is not None else '-':>9} "
                  f"{b['backlog'] if b['backlog'] is not None else '-':>7}" + (f"  {b['error']}" if b["error"] else ""))  # fmt: skip
        arrived = [row for row in rows if row[mode]["rig"].get("success")]
        steps = sorted(row[mode]["rig"]["steps"] for row in arrived)
        print(f"arrived: {len(arrived)} of {len(rows)} ({100 * len(arrived) / max(len(rows), 1):.0f} %); steps of "
              f"those that arrived: median {steps[len(steps) // 2] if steps else '-'}, max {steps[-1] if steps else '-'}")  # fmt: skip


if __name__ == "__main__":
    main()
