"""Simulator of shielded unicycle swarms: dynamics, scenarios, rollouts (and the RL environments)."""
