"""pirl: Physics-Informed RL for maximal safety probability estimation."""

__version__ = "0.1.0"
