"""Clips: the robot keeps the frames and state around each intervention, help request,
e-stop, capture or trigger, and uploads them for labelling (docs/flywheel.md for the file
and the protocol, docs/robot.md "Clips" for the robot's side).

- ``clipfile``: the ``.cfclip`` ZIP and its clip.json record (``ClipMeta``), atomic writes;
- ``ring``: the frames (JPEG) with the agent's state, the last seconds of them;
- ``recorder``: triggers → clips of 10 s before and 5 s after, overlapping ones merged;
- ``triggers``: σ high for a while, a candidate model failing its shadow check;
- ``tap``: the recorder wired to a running agent;
- ``store``: the clip folder, its index and quota;
- ``upload``: the resumable HTTP upload, lowest priority, on its own thread;
- ``keeper``: all of it for one robot.
"""
