"""Live on a slow CPU: `serve --record` on real SocketCAN in the QEMU guest, fed a Fig. 13 log by
canplayer at real time, once with the compiled estimation core and once with its Python source,
alternately.

    # on the host (out/: ignored)
    .venv/bin/brakesense simulate fig13_mu_transition_1800kg --out out/fig13.log
    # in the guest (~6 min)
    bash tools/vcan-vm.sh .venv/bin/python benchmarks/live_guest.py out/fig13.log

The guest is software-emulated (roughly an ECU-class core or slower; tools/vcan-vm.sh). Per run it
prints the service's own end-of-run figures from its recording's last diagnostics record: frames
received against frames played, kernel drops, ticks late beyond 10 ms, the largest lag behind the
bus, ticks whose records were shed, and the data-time lag at the end (last frame's data time against
the last tick). Targets (issue #17): lag at the end <= 100 ms, 0 kernel drops, 0 late ticks beyond
10 ms. Not part of the test suite.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "brakesense.cli"]


def _run(log: Path, pure: bool, work: Path, record: bool = True) -> dict:
    rec = work / (("pure" if pure else "compiled") + ("" if record else "-norecord"))
    rec.mkdir(parents=True)
    env = {k: v for k, v in os.environ.items() if k != "BRAKESENSE_PURE_PYTHON"}
    if pure:
        env["BRAKESENSE_PURE_PYTHON"] = "1"
    err = (work / f"{rec.name}.log").open("w")
    args = [
        *CLI,
        "serve",
        "-i",
        "socketcan",
        "-c",
        "vcan0",
        *(["--record", str(rec)] if record else []),
    ]
    svc = subprocess.Popen(args, env=env, stdout=err, stderr=subprocess.STDOUT, cwd=ROOT)
    t0 = time.monotonic()
    # its start line (after READY's work)
    while "receiving" not in (work / f"{rec.name}.log").read_text():
        if svc.poll() is not None or time.monotonic() - t0 > 600:
            raise RuntimeError((work / f"{rec.name}.log").read_text()[-2000:])
        time.sleep(0.5)
    ready_s = time.monotonic() - t0
    played = sum(1 for line in log.read_text().splitlines() if line.strip())
    t_play = time.monotonic()
    subprocess.run(["canplayer", "-I", str(log), "vcan0=can0"], check=True, timeout=1200)
    play_s = time.monotonic() - t_play
    time.sleep(3.0)  # what is still queued is the lag the figures report
    svc.send_signal(signal.SIGTERM)
    svc.wait(timeout=600)
    err.close()
    text = (work / f"{rec.name}.log").read_text()
    kind = text.split("estimation core: ", 1)[1].split()[0] if "estimation core: " in text else "?"
    out = {
        "core": kind,
        "record": record,
        "ready_s": round(ready_s, 1),
        "play_s": round(play_s, 1),
        "played": played,
    }
    if record:
        out.update(_figures(rec))
    else:  # no recording: the service's last status line says what it received
        stopped = [ln for ln in text.splitlines() if "stopped: " in ln]
        out["stopped"] = stopped[-1].split("stopped: ", 1)[1] if stopped else None
    return out


def _figures(rec: Path) -> dict:
    from brakesense.io.recorder import iter_messages

    files = sorted(rec.glob("*.mcap"))
    diag, last_rx, last_tick = None, None, None
    for f in files:
        for topic, _t, d in iter_messages(
            f, {"/brakesense/diagnostics", "/can/rx", "/brakesense/estimate"}
        ):
            if topic == "/brakesense/diagnostics":
                diag = d
            elif topic == "/can/rx":
                last_rx = d.get("t_us", last_rx)
            else:
                last_tick = d.get("t_us", last_tick)
    out: dict = {"recordings": len(files)}
    if diag is not None:
        hist = diag.get("lag_hist") or [0] * 8
        out.update(
            received=diag.get("frames"),
            kernel_drops=diag.get("kernel_drops"),
            late_ticks_over_10ms=sum(hist[5:]),
            lag_max_ms=round((diag.get("lag_max_us") or 0) / 1000, 1),
            shed_ticks=diag.get("shed_ticks"),
            late_ticks=diag.get("late_ticks"),
        )
    if last_rx is not None and last_tick is not None:
        out["end_lag_ms"] = round((last_rx - last_tick) / 1000, 1)
    return out


def main() -> None:
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    log = Path(sys.argv[1]).resolve()
    results = []
    with tempfile.TemporaryDirectory(prefix="bslive-") as td:
        for pure, record in ((False, True), (True, True), (False, False)):
            results.append(_run(log, pure, Path(td), record))
            print(json.dumps(results[-1]), flush=True)
    print()
    keys = (
        "core",
        "record",
        "ready_s",
        "played",
        "received",
        "kernel_drops",
        "late_ticks_over_10ms",
        "lag_max_ms",
        "end_lag_ms",
        "shed_ticks",
    )
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in results:
        print("| " + " | ".join(str(r.get(k, "-")) for k in keys) + " |")


if __name__ == "__main__":
    main()
