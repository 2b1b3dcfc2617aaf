"""`rig demo` (what `make demo` runs): the paper's speed protocol on the simulated rig, end to end.

One simulated participant; the base drives back and forth over 50 cm at each
of the paper's speeds (0–20 cm/s) through the real BLE driver, the L515 and the
X4M05 simulators record, every trial is scored LiDAR-vs-UWB and catalogued,
and the session report (figures and tables) is written. Trials are shortened
to the shortest that can still be scored, so the whole demo takes a few minutes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rig.report import build_report
from rig.run import run_protocol


def run_demo(args: argparse.Namespace) -> int:
    root = Path(args.output_dir)
    speeds = ",".join(str(int(s)) for s in args.speeds)
    print(f"lidar-rig demo: the speed protocol ({speeds} cm/s, {args.trial_s:g} s each) on the simulated rig; "
          f"archive {root}")
    session = run_protocol("speed", args.participant, sim=True, root=root, assume_yes=True,
                           overrides={"trial_s": args.trial_s, "speeds_cm_s": speeds})
    report = build_report(session.session_id, root=root)
    print(f"session {session.session_id}: "
          f"{sum(t.status == 'complete' for t in session.trials)} of {len(session.trials)} trials complete")
    print(f"report: {report}")
    return 0 if all(t.status == "complete" for t in session.trials) else 1
