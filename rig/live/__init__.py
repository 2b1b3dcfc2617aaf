"""Live view and live analysis of a trial, beside the recorder.

* :mod:`.server` – a Foxglove WebSocket fed by the recorder's tap: every message the recorder writes, served
  while it is written (``rig record``, ``rig run``);
* :mod:`.replay` – ``rig replay``: recordings served on the same WebSocket at real time × R;
* live analysis (issue 11): the readers hand each frame they already receive to a tap (:mod:`rig.record.sources`),
  never a second reader of the device: depth frames into a one-slot newest-frame :class:`~rig.live.mailbox.Mailbox`,
  radar frames into a rolling buffer. :class:`~rig.live.session.LiveAnalysis` runs the LiDAR pipeline
  (:mod:`rig.live.analysis`) and the radar's (:mod:`rig.live.uwb`) in their own threads, writes the results into
  the recording on ``/live/…`` topics (so the server serves them too) and gives the console its status
  (:mod:`rig.live.status`).
"""
