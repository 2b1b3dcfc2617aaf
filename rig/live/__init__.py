"""Live analysis beside the recorder (issue 11): the pipeline on the newest frame, the radar's rolling buffer.

The readers hand each frame they already receive to a tap (:mod:`rig.record.sources`), never a second reader
of the device: depth frames into a one-slot newest-frame :class:`~rig.live.mailbox.Mailbox`, radar frames into
a rolling buffer. :class:`~rig.live.session.LiveAnalysis` runs the LiDAR pipeline
(:mod:`rig.live.analysis`) and the radar's (:mod:`rig.live.uwb`) in their own threads, writes the results into
the recording on ``/live/…`` topics and gives the console its status (:mod:`rig.live.status`).
"""
