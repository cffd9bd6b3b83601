"""The robot's model updater (DESIGN.md, "Model packages and OTA"; docs/ota.md): download,
verify, stage, self-test, shadow, activate, probation, commit or roll back, journalled."""

from robot_agent.updater.journal import Deploy
from robot_agent.updater.machine import Candidate, Check, Updater, UpdaterConfig, UpdateReport
from robot_agent.updater.store import ModelRef

__all__ = ["Candidate", "Check", "Deploy", "ModelRef", "UpdateReport", "Updater", "UpdaterConfig"]
