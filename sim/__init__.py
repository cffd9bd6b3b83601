"""The simulator: fields, renderer, robot dynamics and sensors, scenarios, closed-loop runs.

May import ``cropfollow`` and ``robot_agent`` (DESIGN.md).
"""
