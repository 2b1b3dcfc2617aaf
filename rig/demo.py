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

from rig import strict_json
from rig.report import build_report
from rig.run import run_protocol


def run_demo(args: argparse.Namespace) -> int:
    """Exit 0 when every trial is complete and within the quality limits, 1 otherwise (the README's codes)."""
    root = Path(args.root if args.root is not None else args.demo_root)
    speeds = ",".join(f"{s:g}" for s in args.speeds)
    print(f"lidar-rig demo: the speed protocol ({', '.join(f'{s * 100:g}' for s in args.speeds)} cm/s, "
          f"{args.trial_s:g} s each) on the simulated rig; archive {root}")
    session = run_protocol("speed", args.participant, sim=True, root=root, assume_yes=True,
                           overrides={"trial_s": args.trial_s, "speeds_m_s": speeds})
    report = build_report(session.session_id, root=root)
    good = sum(t.status == "complete" for t in session.trials)
    print(f"session {session.session_id}: {good} of {len(session.trials)} trials complete")
    print(f"report: {report}")
    print(f"archive: {root}; list it with `rig sessions list --root {root}`, "
          f"show this session with `rig sessions show {session.session_id} --root {root}`")
    if args.json:
        strict_json.emit({"session": session.session_id, "archive": str(root), "report": str(report),
                          "trials": {t.name: t.status for t in session.trials}})
    return 0 if good == len(session.trials) else 1
