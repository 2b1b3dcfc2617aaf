"""Live view of a trial: what the recorder writes, served while it is written (and recordings replayed).

* :mod:`.server` – a Foxglove WebSocket fed by the recorder's tap (``rig record``, ``rig run``)
* :mod:`.replay` – ``rig replay``: recordings served on the same WebSocket at real time × R
"""
