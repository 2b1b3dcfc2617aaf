"""`rig bench …`: where speed and accuracy targets are measured, never in unit tests.

Each benchmark lives beside the code it measures; this table is the one place
that lists them. Every benchmark prints a rich table, or with ``--json`` one
JSON object on stdout.
"""

from __future__ import annotations

from rig.lazy_commands import lazy_table

# name: (help, module, name of its add-arguments function, name of its runner)
_TABLE: dict[str, tuple[str, str, str, str]] = {
    "accuracy": ("respiration-rate error over the simulated speed × distance grid (MICP, ICP-only, direct RoI); "
                 "--grid hard: sideways motion, sway, posture, arms, props, re-entry, 1–3 people, with identity",
                 "rig.bench.accuracy", "add_arguments", "bench_accuracy"),
    "projection": ("projection axis (z, RoI normal, principal) and automatic vs hand-drawn RoI, for a person "
                   "turned 0–60° from the camera", "rig.bench.projection", "add_arguments", "bench_projection"),
    "speed": ("frames per second of the whole pipeline on a 60 s L515 trial, per stage",
              "rig.bench.speed", "add_arguments", "bench_speed"),
    "micp": ("ICP/MICP registration time and iterations on synthetic person clouds",
             "rig.bench.micp", "add_arguments", "bench_micp"),
    "segmentation": ("person-segmentation model latency", "pipeline.segmentation_model", "add_arguments",
                     "bench_segmentation"),
    "uwb": ("UWB respiration-rate error against the scene truth over 0.5–5 m", "pipeline.uwb", "add_arguments",
            "bench_uwb"),
    "sync": ("clock synchronisation error against the simulators' true clocks", "rig.clock.bench",
             "add_bench_sync_arguments", "bench_sync"),
    "l515": ("L515 software-device streaming rate and latency", "drivers.l515.bench", "add_arguments", "bench_l515"),
    "segtable": ("paper Table I: Details Lost / Environment of raw vs CLAHE masks (the model's own and the rig's "
                 "final), Rel. error < 5 %, per distance",
                 "pipeline.segmentation_eval", "add_arguments", "bench_segtable"),
    "record": ("recorder throughput: every stream of a trial into one MCAP, drops per topic", "rig.record.bench",
               "add_arguments", "bench_record"),
    "live": ("live analysis beside the recorder: recorder drops, live frames/s, capture-to-live latency, live vs "
             "offline rate, CPU per core", "rig.live.bench", "add_arguments", "bench_live"),
    "reanalyze": ("rig reanalyze's trials per minute with 1 and 2 Dask worker processes on one simulated archive, "
                  "and the speed-up (goal ≥ 1.8×)", "rig.reanalyze.bench", "add_arguments", "bench_reanalyze"),
    "roi-weight": ("the RoI-weight sweep on the simulated speed × distance grid: MICP error per weight and cell, "
                   "is 0.2 the best and how flat is the optimum", "rig.reanalyze.bench", "add_roi_weight_arguments",
                   "bench_roi_weight"),
}


BENCHMARKS = lazy_table(_TABLE)
