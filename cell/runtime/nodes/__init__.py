"""The cell's nodes: camera, tracker, servo core, arm, laser, over Zenoh (cell/runtime/bus.py, cell/runtime/messages.py):
one module per node (base.py: the Node, camera.py, tracker.py, servo.py, arm.py, laser.py; run.py:
building and running one).

Each node is built from its spec (a frozen dataclass, cell/runtime/specs.py) by run.build_node and
run by run.run_node until a stop event is set, either in a process of its own (started with the
``spawn`` method: run.node_main) or in a thread of the caller's process (tests). Every node:

- declares a liveliness token ``.../alive/<node>`` and publishes ``.../health/<node>`` (JSON, 5 Hz):
  state, reason, counters (received, malformed, published), loop figures (rate, period jitter,
  deadline misses) and node-specific fields;
- drops, counts and logs a malformed or wrong-version message; it never crashes on one.

Safety (the arm node is the last line of defence, whatever the servo core does):

- servo core: runs once per features message, and at least every ``period`` s; a features message
  older than ``max_feature_age_s`` (capture time to now), no features for that long, an operator
  state other than running, or a law that stops -> a zero twist with the reason;
- arm node: its own fixed-rate loop (``rate_hz``, 125 by default) streams the newest twist to the
  Arm; it stops the arm (``Arm.stop()``, once per episode) when the twist is older than
  ``max_data_age_s`` measured from the *camera capture* the twist was computed from, or arrived
  more than ``twist_timeout_s`` ago, or the cell is not running; STOP from the operator stops the arm
  at once from the subscriber callback and latches: only a later ARM re-arms (stop always wins).
"""
