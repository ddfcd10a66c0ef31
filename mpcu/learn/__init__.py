"""Learning: the dynamics and curiosity models and how they are trained."""
