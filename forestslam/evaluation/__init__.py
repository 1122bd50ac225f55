"""Evaluation: trajectories (RPE/ATE by the BotanicGarden protocol, with evo), matching precision, and
the published numbers they are compared with."""
