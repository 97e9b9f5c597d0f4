"""Rollouts: the closed-loop engine, the language sources it queries, the episode store, the executors
that spread rollout jobs over workers, and the LeRobot export of stored episodes."""
