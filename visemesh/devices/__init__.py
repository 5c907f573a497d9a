"""Devices: the range finder's serial protocol (`rangefinder`) and taking a scan over it
with the port held (`scanner`)."""
