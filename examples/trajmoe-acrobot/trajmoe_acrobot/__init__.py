"""trajmoe-acrobot: an underactuated swing-up System for trajmoe, registered as an entry point.

``make_system()`` is the zero-argument factory that the entry-point group ``trajmoe.systems``
names (see pyproject.toml); everything else lives in :mod:`trajmoe_acrobot.acrobot`.
"""

from trajmoe_acrobot.acrobot import make_system

__all__ = ["make_system"]
