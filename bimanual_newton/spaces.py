"""Observation and action layout (the public name); defined once in :mod:`scenes.spaces`."""

from scenes.spaces import *  # noqa: F401,F403
from scenes.spaces import __all__, __doc__  # noqa: F401
