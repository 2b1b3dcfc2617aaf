"""`rig score`: LiDAR respiration against the UWB reference, per person, on the host timeline.

One job per module:

* :mod:`rig.score.metrics` – the comparison itself, pure functions over arrays (rate error,
  Bland–Altman, Pearson r, lagged waveform correlation, target association);
* :mod:`rig.score.streams` – reading the radar frames and depth times from a recording;
* :mod:`rig.score.chain` – one recording through streams, pipelines, association and metrics;
* :mod:`rig.score.simulated_uwb` – the simulated radar for simulated recordings;
* :mod:`rig.score.cli` – ``rig score``: ``<trial>.score.json``, the catalog, the printed table.

The names below are the package's public API, used by ``rig run``, ``rig report`` and the protocols.
"""

from rig.score.chain import (MatchedRespiration, ScoreReport, analyze_lidar, check_overlap, match_respiration,
                             score_matched, score_recording)
from rig.score.cli import SCORE_SUFFIX, catalog_scores, run_score, score_path
from rig.score.metrics import (PairScore, ScoreConfig, associate_targets, bland_altman, common_grid, compare_pair,
                               lagged_correlation, lidar_target_position, pearson)
from rig.score.simulated_uwb import add_simulated_uwb, write_uwb_frames
from rig.score.streams import UwbStream, depth_log_times_ns, read_uwb_stream

__all__ = ["ScoreConfig", "ScoreReport", "PairScore", "MatchedRespiration", "score_recording", "score_matched", "match_respiration",
           "analyze_lidar", "check_overlap", "write_uwb_frames", "add_simulated_uwb", "read_uwb_stream", "UwbStream",
           "depth_log_times_ns", "associate_targets", "lidar_target_position", "compare_pair", "common_grid",
           "lagged_correlation", "bland_altman", "pearson", "score_path", "catalog_scores", "run_score", "SCORE_SUFFIX"]
