"""Systems: controlled SDEs with a safe set. See :mod:`pirl_cli.systems.base`."""

from .base import Box, BoxUnion, System
from .beard import Beard
from .cartpole import CartPole
from .dubins import Dubins
from .interval import Interval
from .pendulum import Pendulum
from .reach1d import Reach1D

__all__ = ["Box", "BoxUnion", "System", "Beard", "CartPole", "Dubins", "Interval", "Pendulum",
           "Reach1D"]
