"""Simulated devices implementing drivers.interfaces: the simulated cell's camera (cell_camera.py,
rendering where the UR emulator's arm is), a replay camera (replay_camera.py), a null arm
(null_arm.py) — cell/devices.py makes them from a spec — and a World seen as a camera, with the k
probe's jog, for the teach procedure on a simulated world (world_camera.py)."""
