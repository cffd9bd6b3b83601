"""Hardware adapters: what implements ``robot_agent.hardware``'s Protocols on a real robot,
picked by name in the robot's config (``robot_agent.robot_config``).

An adapter is a factory ``make(options, context) -> Camera | Drive | Imu | Odometry``: it
gets its config table's options (everything in ``[camera]``, ``[drive]``, … but
``adapter``) and an ``AdapterContext`` (the clock, the model's input size, the config's
folder). A config names a built-in adapter, or any installed one as ``"package.module:make"``
(docs/robot.md, "Adding an adapter"). Built in:

- camera ``opencv``: ``robot_agent.adapters.opencv_camera`` (V4L2 device, RTSP, video file);
- drive ``dry-run``: commands nothing and says so (``robot_agent.adapters.dry_run``);
- imu / odometry ``none``: not fitted; the agent runs without them and safety says so.

No motor, gyro or encoder driver is built in: those are the robot's own.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robot_agent.hardware import Camera, Clock, Drive, Imu, Odometry

KINDS: dict[str, type] = {"camera": Camera, "drive": Drive, "imu": Imu, "odometry": Odometry}
BUILTIN: dict[str, dict[str, str]] = {
    "camera": {"opencv": "robot_agent.adapters.opencv_camera:make"},
    "drive": {"dry-run": "robot_agent.adapters.dry_run:make_drive"},
    "imu": {"none": "robot_agent.adapters.dry_run:make_none"},
    "odometry": {"none": "robot_agent.adapters.dry_run:make_none"},
}


class AdapterError(ValueError):
    """An adapter that cannot be found or built; the message says which and how to fix it."""


@dataclass(frozen=True)
class AdapterContext:
    clock: Clock
    input_width: int  # the model's input size: a camera delivers frames of this size
    input_height: int
    config_dir: Path  # relative paths in the options are relative to the config file


def load_adapter(kind: str, name: str, options: dict[str, Any], context: AdapterContext) -> Any:
    builtin = BUILTIN[kind]
    target = builtin.get(name) or (name if ":" in name else None)
    if target is None:
        raise AdapterError(
            f"[{kind}] adapter = {name!r} is not known: built in are "
            f"{', '.join(repr(n) for n in builtin)}; for your robot's own driver give "
            f'"package.module:make" (docs/robot.md, "Adding an adapter")'
        )
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise AdapterError(
            f"[{kind}] adapter = {name!r}: module {module_name} is not installed ({exc}); "
            "install the driver's package on the robot"
        ) from exc
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise AdapterError(f"[{kind}] adapter = {name!r}: {module_name} has no function {attr}")
    try:
        adapter = factory(options, context)
    except AdapterError:
        raise
    except (ValueError, TypeError, OSError) as exc:
        raise AdapterError(f"[{kind}] adapter = {name!r}: {exc}") from exc
    if not isinstance(adapter, KINDS[kind]):
        raise AdapterError(
            f"[{kind}] adapter = {name!r} gave a {type(adapter).__name__}, which does not "
            f"implement robot_agent.hardware.{KINDS[kind].__name__}"
        )
    return adapter
