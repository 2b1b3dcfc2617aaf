"""The trial recorder: every device stream into one crash-safe MCAP per trial.

* :mod:`.recorder` – bounded queues, the one writer thread, time-based chunk flushes, stats
* :mod:`.sources` – one reader per device (L515, X4M05, robot base) with its clock model
* :mod:`.session` – one recording session over a device set (lab or simulated): open, record, close safely
* :mod:`.free_running` – ``rig record``
* :mod:`.motion` – the base's back-and-forth motion beside a recording
* :mod:`.recover` – ``rig recover`` and ``rig inspect``
* :mod:`.bench` – ``rig bench record``
"""

from rig.record.recorder import Recorder, RecorderConfig, RecordSummary, Stream

__all__ = ["Recorder", "RecorderConfig", "RecordSummary", "Stream"]
