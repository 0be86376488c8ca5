"""Simulated devices implementing drivers.interfaces (Camera, Arm): the simulated cell's camera,
a replay camera, a null arm. cell/devices.py makes them from a spec."""
