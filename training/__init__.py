"""Perception training off the robot: datasets, model, recipe, evaluation, ONNX export.

May import ``cropfollow``; the only package that imports torch (DESIGN.md).
"""
