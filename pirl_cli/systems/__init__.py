"""Systems: controlled SDEs with a safe set. See :mod:`pirl_cli.systems.base`."""

from pirl_cli.systems.base import Box, BoxUnion, System
from pirl_cli.systems.beard import Beard
from pirl_cli.systems.cartpole import CartPole
from pirl_cli.systems.dubins import Dubins
from pirl_cli.systems.interval import Interval
from pirl_cli.systems.pendulum import Pendulum
from pirl_cli.systems.reach1d import Reach1D

__all__ = ["Box", "BoxUnion", "System", "Beard", "CartPole", "Dubins", "Interval", "Pendulum",
           "Reach1D"]
