"""Systems: controlled SDEs with a safe set. See :mod:`pirl_cli.systems.base`."""

from .base import Box, BoxUnion, System
from .beard import Beard

__all__ = ["Box", "BoxUnion", "System", "Beard"]
