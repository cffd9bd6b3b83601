"""Imported by the kill tests' forkserver before it forks any child: the updater's modules
and onnxruntime's one-time set-up (its environment, made by the first session), so that
each killed-and-restarted child spends its time in the updater, not in start-up. A
single-threaded session starts no thread pool, so nothing is lost across the fork."""

from robot_agent.perception import make_session
from tests.fleet import tiny_network
from tests.robot_agent.updater import ota_child  # noqa: F401 (preloaded for the children)

make_session(tiny_network(), threads=1)
