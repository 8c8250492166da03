"""Learning: the augmented problem, the Q-network ensemble and its fused derivative workspace, the
losses, replay, optimiser, random streams, and the algorithms (DQN-PIRL, TD3-PIRL). Imports
systems and the base utilities, never truth."""
