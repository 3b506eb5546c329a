"""Moved to ``tests/support`` (one test support package); kept so that imports not yet moved still work."""

from support import *  # noqa: F403
from support import __all__  # noqa: F401
