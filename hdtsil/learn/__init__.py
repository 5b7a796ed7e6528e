"""Learning rules: PPO, supervised imitation (SL), self-imitation (SIL) and loss guards."""
