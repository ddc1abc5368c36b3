"""PointReach: a goal-hidden 2-D reaching task (see README.md)."""
