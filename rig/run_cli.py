"""``rig run``'s command line: arguments in, one protocol session, the result out (table or JSON), the exit code.

Exit codes: 0 every trial completed (or was already); 1 a trial was aborted, failed to score or is degraded
(outside the rig profile's ``[quality]`` limits);
2 a bad command line, a failed plan check or a device missing (``rig: error: …``); 130 Ctrl-C/SIGTERM.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from protocols.api import parse_overrides
from rig import strict_json
from rig.run import SessionResult, run_protocol


def session_json(result: SessionResult) -> dict[str, Any]:
    return {"session_id": result.session_id, "protocol": result.protocol, "participants": list(result.participants),
            "dry_run": result.dry_run, "planned_s": result.plan.total_s, "interrupted": result.interrupted,
            "checks": [dataclasses.asdict(c) for c in result.plan.checks],
            "trials": [{"name": t.name, "status": t.status, "path": str(t.path) if t.path else None,
                        "scores": t.scores, "error": t.error, "lidar_hz": t.lidar_hz, "uwb_hz": t.uwb_hz,
                        "quality": t.quality, "conditions": t.conditions} for t in result.trials]}


def cli_run(args: argparse.Namespace) -> int:
    """``rig run``: exit 0 when every trial completed (or was already), 1 when one was aborted, failed to score
    or is degraded."""
    result = run_protocol(args.protocol, args.participant, sim=args.sim, overrides=parse_overrides(args.overrides),
                          root=args.root, assume_yes=args.yes, dry_run=args.dry_run, resume=args.resume, rig=args.rig,
                          live=not getattr(args, "no_live", False))
    if args.json:
        strict_json.emit(session_json(result))
    bad = [t for t in result.trials if t.status in ("aborted", "degraded") or (t.status == "complete" and t.error)]
    return 1 if bad else 0


__all__ = ["cli_run", "session_json"]
