"""The rig's one exception type for bad input and device trouble.

Anything raised as :class:`RigError` reaches the operator as a single line
(``rig: error: …``) naming the file, field, frame or byte offset at fault,
never as a traceback.
"""


class RigError(Exception):
    """A user-facing failure: bad input, a missing device, a violated limit."""
