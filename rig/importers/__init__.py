"""Readers for recordings made by other tools, and their conversion to the rig's MCAP format.

One module per source (``strayscanner``: the iPhone Stray Scanner app's export
folder). Each exposes a frame iterator the pipeline reads directly and an
``import_…`` function that writes a recording (see :mod:`rig.recording`); the
``rig import <source>`` subcommands in :mod:`rig.cli` call the latter. RealSense
``.bag`` files are read by the L515 driver itself (:mod:`drivers.l515.bag`).
"""
