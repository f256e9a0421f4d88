"""Simulated CiA 402 servo drives on CANopen (python canopen LocalNode), and the simulated cell's plant."""
