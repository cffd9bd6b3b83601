"""Onboard autonomy: perception, estimator, controller, safety, agent loop, link, updater.

Imports ``cropfollow`` only; never torch, fastapi or sim (DESIGN.md).
"""
